"""Shared test setup: CPU JAX, and the tiny config/model/params built once per session (compiles dominate)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_config():
    from configs import libero
    return libero.get_config("tiny")


@pytest.fixture(scope="session")
def tiny_batch(tiny_config):
    import jax.numpy as jnp
    from geovla_jax.data.synthetic import synthetic_batch
    return {k: jnp.asarray(v) for k, v in synthetic_batch(tiny_config, 4, seed=0).items()}


@pytest.fixture(scope="session")
def tiny_model(tiny_config, tiny_batch):
    """(model, params) of the tiny GeoVLA, with a non-zero output head so gradients reach every expert."""
    import jax
    from geovla_jax.models.geovla import GeoVLA, init_params
    model = GeoVLA(tiny_config.model)
    params = jax.jit(lambda r: init_params(model, tiny_config, r, tiny_batch))(jax.random.PRNGKey(0))
    head = params["params"]["action_expert"]["head"]
    head["kernel"] = 0.02 * jax.random.normal(jax.random.PRNGKey(1), head["kernel"].shape)
    return model, params

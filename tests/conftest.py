"""Shared test setup: CPU JAX, and the tiny config/model/params built once per session (compiles dominate)."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# One persistent XLA cache for the session and the subprocesses it starts: the same train step,
# compiled by several tests (and by every restart of a killed train.py), compiles once.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "geovla_jax_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# XLA's cheapest CPU backend settings for every program the tests (and the subprocesses they start)
# compile: the slim train step's init + first step compile in 36 s instead of 77 s here, at ~2.5x the step's
# run time, which a test's few steps never notice. Real runs keep XLA's defaults (nothing outside the tests
# sets these). TensorFlow's XLA knows both flags, so its import does not abort on them.
CHEAP_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {CHEAP_COMPILE_FLAGS}".strip()

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_config():
    from geovla_jax.configs import libero
    return libero.get_config("tiny")


@pytest.fixture(scope="session")
def tiny_batch(tiny_config):
    """The model's input (points, not depth) of a synthetic batch of 4."""
    import jax.numpy as jnp
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.shared.transforms import model_inputs
    return {k: jnp.asarray(v) for k, v in model_inputs(synthetic_batch(tiny_config, 4, seed=0), tiny_config).items()}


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

"""The composed GeoVLA: sampling, modality masking, guidance, and overfitting one batch."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from geovla_jax.models.dit import MODE_GEO_ONLY, MODE_VL_ONLY
from geovla_jax.models.geovla import GeoVLA, compute_loss, sample_actions


@pytest.fixture(scope="module")
def sampler(tiny_config, tiny_model):
    model, _ = tiny_model
    return jax.jit(lambda p, b, r, s: sample_actions(model, p, b, r, tiny_config, cfg_scale=s),
                   static_argnums=3)


def test_sampling_is_deterministic_for_a_seed_and_in_range(tiny_model, tiny_batch, sampler):
    _, params = tiny_model
    a1 = sampler(params, tiny_batch, jax.random.PRNGKey(7), 1.5)
    a2 = sampler(params, tiny_batch, jax.random.PRNGKey(7), 1.5)
    a3 = sampler(params, tiny_batch, jax.random.PRNGKey(8), 1.5)
    assert a1.shape == (4, 16, 7)
    np.testing.assert_array_equal(a1, a2)
    assert float(jnp.abs(a1 - a3).max()) > 1e-4
    assert float(jnp.abs(a1).max()) <= 1.0


def test_guidance_scale_one_equals_the_plain_conditional_sampler(tiny_config, tiny_model, tiny_batch, sampler):
    model, params = tiny_model
    guided = sampler(params, tiny_batch, jax.random.PRNGKey(3), 1.0)
    # s = 1 takes the unguided path; recompute with the guided formula at s = 1 by hand via s = 1 + tiny
    near = sampler(params, tiny_batch, jax.random.PRNGKey(3), 1.0 + 1e-6)
    np.testing.assert_allclose(guided, near, atol=1e-4)
    far = sampler(params, tiny_batch, jax.random.PRNGKey(3), 3.0)
    assert float(jnp.abs(far - guided).max()) > 1e-5


@pytest.fixture(scope="module")
def encoder(tiny_model):
    model, params = tiny_model
    return jax.jit(lambda b, m: model.apply(params, b, m, method=GeoVLA.encode))


def test_dropped_modalities_do_not_influence_their_features(tiny_batch, encoder):
    b = tiny_batch["image"].shape[0]
    other = dict(tiny_batch)
    other["image"] = 255 - tiny_batch["image"]
    other["points"] = tiny_batch["points"] + 0.1
    geo_only = jnp.full((b,), MODE_GEO_ONLY, jnp.int32)
    vl_only = jnp.full((b,), MODE_VL_ONLY, jnp.int32)
    full = jnp.zeros((b,), jnp.int32)
    # geo_only: the VLM feature must not depend on the image
    np.testing.assert_array_equal(encoder(tiny_batch, geo_only)[0], encoder(other, geo_only)[0])
    # vl_only: the point feature must not depend on the point map
    np.testing.assert_array_equal(encoder(tiny_batch, vl_only)[1], encoder(other, vl_only)[1])
    # full: both change
    f0, f1 = encoder(tiny_batch, full), encoder(other, full)
    assert float(jnp.abs(f0[0] - f1[0]).max()) > 1e-6 and float(jnp.abs(f0[1] - f1[1]).max()) > 1e-6


@pytest.mark.slow
def test_tiny_geovla_overfits_one_batch(tiny_config, tiny_model, tiny_batch):
    model, params = tiny_model
    opt = optax.adamw(3e-3, weight_decay=0.0)   # falls ~17x in 300 steps here (1e-3: ~9x)
    state = opt.init(params)

    @jax.jit
    def step(params, state, rng):
        (loss, _), grads = jax.value_and_grad(
            lambda p: compute_loss(model, p, tiny_batch, rng, tiny_config), has_aux=True)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    losses = []
    for i in range(300):
        params, state, loss = step(params, state, jax.random.PRNGKey(i))
        losses.append(float(loss))
    first, last = np.mean(losses[:10]), np.mean(losses[-50:])
    assert last * 10 <= first, f"loss fell only from {first:.4f} to {last:.4f}"


def test_2d_baseline_has_no_point_encoder_and_its_actions_ignore_the_points(tiny_config, tiny_batch):
    from geovla_jax.models.geovla import init_params

    config = tiny_config.copy_and_resolve_references()
    config.model.use_point_branch = False
    model = GeoVLA(config.model)
    params = jax.jit(lambda r: init_params(model, config, r, tiny_batch))(jax.random.PRNGKey(0))
    assert "pen" not in params["params"] and "vlm" in params["params"]
    head = params["params"]["action_expert"]["head"]
    head["kernel"] = 0.02 * jax.random.normal(jax.random.PRNGKey(1), head["kernel"].shape)
    sample = jax.jit(lambda b: sample_actions(model, params, b, jax.random.PRNGKey(2), config, num_steps=2))
    moved = dict(tiny_batch, points=tiny_batch["points"] + 0.3, point_valid=~tiny_batch["point_valid"])
    recoloured = dict(tiny_batch, image=255 - tiny_batch["image"])
    np.testing.assert_array_equal(sample(tiny_batch), sample(moved))
    assert float(jnp.abs(sample(tiny_batch) - sample(recoloured)).max()) > 1e-6   # the image still counts

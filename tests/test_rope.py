"""Rotary embeddings: scores depend on relative position only."""

import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.models.attention import attention_weights
from geovla_jax.models.rope import apply_rotary, axis_pair_counts, rope_1d_angles, rope_3d_angles


def _logits(q, k, qa, ka):
    qr, kr = apply_rotary(q, qa), apply_rotary(k, ka)
    return jnp.einsum("bqhd,bkhd->bhqk", qr, kr)


def test_rope3d_scores_depend_only_on_relative_position():
    rng = np.random.default_rng(0)
    head_dim = 12
    q = jnp.asarray(rng.normal(size=(1, 5, 2, head_dim)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 7, 2, head_dim)), jnp.float32)
    pq = jnp.asarray(rng.uniform(-0.5, 0.5, (1, 5, 3)), jnp.float32)
    pk = jnp.asarray(rng.uniform(-0.5, 0.5, (1, 7, 3)), jnp.float32)
    base = _logits(q, k, rope_3d_angles(pq, head_dim), rope_3d_angles(pk, head_dim))
    shift = jnp.array([0.13, -0.4, 0.27])
    moved = _logits(q, k, rope_3d_angles(pq + shift, head_dim), rope_3d_angles(pk + shift, head_dim))
    np.testing.assert_allclose(moved, base, atol=2e-4)
    # moving a single key point changes its column and only its column
    pk2 = pk.at[0, 3].add(jnp.array([0.05, 0.0, -0.02]))
    changed = _logits(q, k, rope_3d_angles(pq, head_dim), rope_3d_angles(pk2, head_dim))
    diff = jnp.abs(changed - base).max(axis=(0, 1, 2))
    assert diff[3] > 1e-2
    np.testing.assert_allclose(np.delete(np.asarray(diff), 3), 0.0, atol=1e-5)


def test_rope3d_each_axis_gets_its_own_band():
    assert axis_pair_counts(12) == (2, 2, 2)
    assert axis_pair_counts(8) == (2, 1, 1)
    head_dim = 8
    q = jnp.ones((1, 1, 1, head_dim))
    k = jnp.ones((1, 1, 1, head_dim))
    origin = jnp.zeros((1, 1, 3))
    for axis in range(3):
        p = origin.at[0, 0, axis].set(0.1)
        s0 = _logits(q, k, rope_3d_angles(origin, head_dim), rope_3d_angles(origin, head_dim))
        s1 = _logits(q, k, rope_3d_angles(origin, head_dim), rope_3d_angles(p, head_dim))
        assert abs(float(s1[0, 0, 0, 0] - s0[0, 0, 0, 0])) > 1e-3, f"axis {axis} has no effect"


def test_rope1d_is_a_norm_preserving_rotation_matching_the_closed_form():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 3, 8))
    pos = jnp.arange(4)[None].repeat(2, 0)
    y = apply_rotary(x, rope_1d_angles(pos, 8))
    np.testing.assert_allclose(jnp.linalg.norm(y, axis=-1), jnp.linalg.norm(x, axis=-1), rtol=1e-5)
    # position 2, pair 1: angle = 2 * 10000^(-1/4)
    theta = 2 * 10000 ** (-1 / 4)
    a, b = x[0, 2, 0, 1], x[0, 2, 0, 5]
    np.testing.assert_allclose(y[0, 2, 0, 1], a * np.cos(theta) - b * np.sin(theta), rtol=1e-5)
    np.testing.assert_allclose(y[0, 2, 0, 5], b * np.cos(theta) + a * np.sin(theta), rtol=1e-5)


def test_masked_keys_get_exactly_zero_weight_and_all_masked_rows_stay_finite():
    q = jax.random.normal(jax.random.PRNGKey(1), (1, 2, 1, 4))
    k = jax.random.normal(jax.random.PRNGKey(2), (1, 3, 1, 4))
    mask = jnp.array([[[True, False, True], [False, False, False]]])
    w = attention_weights(q, k, mask)
    assert float(w[0, 0, 0, 1]) == 0.0
    np.testing.assert_allclose(w[0, 0, 0].sum(), 1.0, rtol=1e-6)
    assert bool(jnp.all(jnp.isfinite(w)))

"""Action normalisation: invertible inside [q01, q99], clipped outside, gripper +-1 in either convention."""

import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.data import normalization as nz


def _stats(gripper_raw, close_is_max=True):
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.normal(0, [0.01, 0.02, 0.03, 0.1, 0.2, 0.3], (500, 6)),
                              np.asarray(gripper_raw)[:, None]], axis=1)
    return {"demo": {"action": nz.summarize(actions), "gripper": nz.gripper_values(actions[:, -1], close_is_max)}}


def test_unnormalize_inverts_normalize_inside_the_quantile_box():
    stats = _stats(np.tile([-1.0, 1.0], 250))
    s = stats["demo"]["action"]
    rng = np.random.default_rng(1)
    inside = rng.uniform(s["q01"], s["q99"], (64, 7)).astype(np.float32)
    inside[:, -1] = rng.choice([-1.0, 1.0], 64)
    normed = nz.normalize_actions(inside, stats)
    assert normed.dtype == np.float32 and np.abs(normed).max() <= 1
    np.testing.assert_allclose(nz.unnormalize_actions(normed, stats), inside, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(normed[:, -1], inside[:, -1])   # +1 close / -1 open kept


def test_values_beyond_the_quantiles_clip_to_unit_bounds_and_numpy_equals_jnp():
    stats = _stats(np.tile([-1.0, 1.0], 250))
    far = np.array([[10.0] * 6 + [0.9], [-10.0] * 6 + [-0.7]], np.float32)
    normed = nz.normalize_actions(far, stats)
    np.testing.assert_array_equal(normed, [[1.0] * 7, [-1.0] * 7])
    np.testing.assert_allclose(np.asarray(nz.normalize_actions(jnp.asarray(far), stats)), normed)
    np.testing.assert_allclose(np.asarray(nz.unnormalize_actions(jnp.asarray(normed), stats)),
                               nz.unnormalize_actions(normed, stats), rtol=1e-6)


def test_open_is_one_gripper_convention_maps_close_to_plus_one_and_back():
    stats = _stats(np.tile([0.0, 1.0], 250), close_is_max=False)   # raw 1 = open, 0 = close
    raw = np.zeros((3, 7), np.float32)
    raw[:, -1] = [1.0, 0.0, 0.2]
    normed = nz.normalize_actions(raw, stats)
    np.testing.assert_array_equal(normed[:, -1], [-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(nz.unnormalize_actions(normed, stats)[:, -1], [1.0, 0.0, 0.0])


def test_constant_dimension_normalises_to_zero_not_nan():
    actions = np.zeros((10, 7), np.float32)
    actions[:, -1] = [1, -1] * 5
    stats = {"action": nz.summarize(actions), "gripper": nz.gripper_values(actions[:, -1])}
    assert np.isfinite(nz.normalize_actions(actions, stats)).all()
    np.testing.assert_array_equal(nz.normalize_actions(actions, stats)[:, :6], 0.0)


def test_ambiguous_statistics_dict_is_rejected():
    stats = {**_stats(np.tile([-1.0, 1.0], 250)), "other": _stats(np.tile([-1.0, 1.0], 250))["demo"]}
    with pytest.raises(ValueError, match="one dataset's statistics"):
        nz.normalize_actions(np.zeros((1, 7), np.float32), stats)

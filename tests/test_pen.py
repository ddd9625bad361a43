"""Point Embedding Network: the anchor, masking of invalid points, pooling, and the baseline encoders."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.shared import geometry
from geovla_jax.models.pen import PEN, make_point_encoder, masked_adaptive_max_pool


@pytest.fixture(scope="module")
def pen(tiny_config):
    cfg = tiny_config.model.pen
    module = PEN(cfg)
    p = cfg.map_size
    pts = jnp.zeros((2, p, p, 3))
    params = module.init(jax.random.PRNGKey(0), pts, jnp.ones((2, p, p), bool))
    apply = jax.jit(lambda pts, v: module.apply(params, pts, v, return_tokens=True))
    return cfg, apply


def _scene(cfg, seed=0):
    """Points on a table 0.3 m below the end-effector plus one block whose top reaches near the EE."""
    rng = np.random.default_rng(seed)
    p, g = cfg.map_size, cfg.grid
    ys, xs = np.meshgrid(np.linspace(-0.4, 0.4, p), np.linspace(-0.4, 0.4, p), indexing="ij")
    pts = np.stack([xs, ys, np.full_like(xs, -0.3)], -1) + rng.normal(0, 0.002, (p, p, 3))
    s = p // g
    # cell (1, 2) holds a block top at 1 cm from the end-effector
    pts[1 * s:2 * s, 2 * s:3 * s] = [0.01, 0.0, -0.005] + rng.normal(0, 0.001, (s, s, 3))
    return np.stack([pts, pts]).astype(np.float32), np.ones((2, p, p), bool)


def test_anchor_is_the_token_nearest_the_end_effector(pen):
    cfg, apply = pen
    pts, valid = _scene(cfg)
    _, info = apply(pts, valid)
    g = cfg.grid
    expected_cell = 1 * g + 2
    norms = np.linalg.norm(np.asarray(info["positions"]), axis=-1)
    assert int(np.argmin(norms[0])) == expected_cell
    np.testing.assert_allclose(info["anchor_pos"][0], info["positions"][0, expected_cell], atol=1e-6)
    # invalidating that cell moves the anchor elsewhere
    s = cfg.map_size // g
    v2 = valid.copy()
    v2[:, 1 * s:2 * s, 2 * s:3 * s] = False
    _, info2 = apply(pts, v2)
    assert not bool(info2["token_mask"][0, expected_cell])
    assert float(np.linalg.norm(info2["anchor_pos"][0])) > 0.25


@pytest.mark.parametrize("bad", [np.nan, np.inf, 0.0, -0.5])
def test_bad_depth_pixels_are_masked_and_do_not_change_the_output(pen, bad):
    cfg, apply = pen
    p = cfg.map_size
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.8, 1.2, (2, p, p)).astype(np.float32)
    holes = rng.random((2, p, p)) < 0.15
    k = geometry.intrinsics_from_fov(p, p, 60.0)
    cam = geometry.look_at((0.0, -0.6, 0.9), (0.0, 0.0, 0.0))
    ee = jnp.array([0.0, 0.0, 0.2])

    def run(fill):
        pts, valid = geometry.depth_to_points(np.where(holes, fill, depth), k, cam, ee)
        out, _ = apply(pts, valid)
        return np.asarray(out)

    reference = run(-1.0)  # negative depth: invalid
    out = run(bad)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, reference)
    # and the holes matter at all: filling them with real depth changes the output
    assert np.abs(run(1.0) - reference).max() > 1e-6


def test_cells_without_valid_points_do_not_change_the_output(pen):
    cfg, apply = pen
    pts, valid = _scene(cfg, seed=2)
    g, s = cfg.grid, cfg.map_size // cfg.grid
    valid[:, 3 * s:, 3 * s:] = False  # the last cell (3, 3) loses every point
    out, info = apply(pts, valid)
    assert not bool(info["token_mask"][0, g * g - 1])
    garbage = pts.copy()
    garbage[:, 3 * s:, 3 * s:] = np.random.default_rng(3).normal(0, 5, garbage[:, 3 * s:, 3 * s:].shape)
    out2, _ = apply(garbage, valid)
    np.testing.assert_array_equal(np.asarray(out2), np.asarray(out))


def test_all_invalid_point_map_gives_finite_output(pen):
    cfg, apply = pen
    p = cfg.map_size
    out, info = apply(jnp.full((2, p, p, 3), jnp.nan), jnp.zeros((2, p, p), bool))
    assert bool(jnp.all(jnp.isfinite(out)))
    assert not bool(info["token_mask"].any())


def test_masked_adaptive_max_pool_matches_numpy_over_valid_entries():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(1, 7, 7, 2)).astype(np.float32)
    valid = rng.random((1, 7, 7)) < 0.6
    valid[0, :3, :3] = False  # bin (0, 0) of 7 -> 3: rows/cols 0..2 (ceil end)
    out, v = masked_adaptive_max_pool(jnp.asarray(x), jnp.asarray(valid), 3)
    for i in range(3):
        for j in range(3):
            r0, r1 = (i * 7) // 3, -((-(i + 1) * 7) // 3)
            c0, c1 = (j * 7) // 3, -((-(j + 1) * 7) // 3)
            cell, cv = x[0, r0:r1, c0:c1], valid[0, r0:r1, c0:c1]
            assert bool(v[0, i, j]) == bool(cv.any())
            expected = cell[cv].max(axis=0) if cv.any() else np.zeros(2)
            np.testing.assert_allclose(out[0, i, j], expected, rtol=1e-6)


@pytest.mark.parametrize("variant", [("encoder", "mlp"), ("encoder", "pointnet"), ("anchor", "max"),
                                     ("anchor", "mean"), ("pos_encoding", "learned1d")])
def test_ablation_encoders_ignore_invalid_points_and_have_the_right_width(tiny_config, variant):
    cfg = tiny_config.model.pen.copy_and_resolve_references()
    setattr(cfg, *variant)
    enc = make_point_encoder(cfg, jnp.float32)
    pts, valid = _scene(cfg, seed=5)
    params = enc.init(jax.random.PRNGKey(0), pts, valid)
    f = jax.jit(lambda p, v: enc.apply(params, p, v))
    out = f(pts, valid)
    assert out.shape == (2, cfg.width)
    valid2 = valid.copy()
    valid2[:, :8] = False
    noisy = pts.copy()
    noisy[:, :8] = np.nan
    np.testing.assert_allclose(np.asarray(f(noisy, valid2)), np.asarray(f(pts, valid2)), rtol=0, atol=0)
    assert np.abs(np.asarray(f(pts, valid2)) - np.asarray(out)).max() > 0


def test_unknown_encoder_is_named(tiny_config):
    cfg = tiny_config.model.pen.copy_and_resolve_references()
    cfg.encoder = "voxelnet"
    with pytest.raises(ValueError, match="voxelnet"):
        make_point_encoder(cfg, jnp.float32)

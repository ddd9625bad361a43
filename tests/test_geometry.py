"""Depth back-projection: round trip with projection, known planes, bad depth, the ee_pose frame, the crop."""

import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.shared import geometry


def _random_camera(rng):
    k = np.array([[rng.uniform(40, 90), 0, rng.uniform(20, 30)],
                  [0, rng.uniform(40, 90), rng.uniform(20, 30)],
                  [0, 0, 1]], np.float32)
    eye = rng.uniform([-1, -1, 0.8], [1, 1, 1.5])
    target = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.1])
    return k, np.asarray(geometry.look_at(eye, target))


def test_backprojection_and_projection_round_trip_for_random_cameras():
    rng = np.random.default_rng(0)
    for _ in range(5):
        k, cam_to_base = _random_camera(rng)
        depth = rng.uniform(0.5, 2.0, (48, 50)).astype(np.float32)
        ee = rng.uniform(-0.3, 0.3, 3).astype(np.float32)
        pts, valid = geometry.depth_to_points(depth, k, cam_to_base, ee)
        assert bool(valid.all())
        uvz = geometry.project_points((pts + ee).reshape(-1, 3), k, cam_to_base)
        v, u = np.meshgrid(np.arange(48), np.arange(50), indexing="ij")
        np.testing.assert_allclose(uvz[:, 0], u.ravel(), atol=2e-3)
        np.testing.assert_allclose(uvz[:, 1], v.ravel(), atol=2e-3)
        np.testing.assert_allclose(uvz[:, 2], depth.ravel(), rtol=1e-4)


def test_table_plane_at_known_depth_lands_at_known_height():
    # Camera 1.2 m above the table looking straight down: depth 1.2 everywhere -> z = 0 in the base.
    k = np.asarray(geometry.intrinsics_from_fov(32, 32, 60.0))
    cam = np.asarray(geometry.look_at((0.1, 0.0, 1.2), (0.1, 0.0, 0.0), up=(1.0, 0.0, 0.0)))
    depth = np.full((32, 32), 1.2, np.float32)
    ee = np.array([0.1, 0.0, 0.3], np.float32)
    pts, valid = geometry.depth_to_points(depth, k, cam, ee)
    np.testing.assert_allclose(pts[..., 2], -0.3, atol=1e-5)  # table is 0.3 m below the end-effector
    # the central pixel sits right under the camera
    c = np.asarray(pts)[15:17, 15:17, :2].mean(axis=(0, 1))
    np.testing.assert_allclose(c, [0.0, 0.0], atol=1e-5)


def test_hand_computed_pixel():
    k = np.array([[100.0, 0, 10], [0, 50.0, 5], [0, 0, 1]], np.float32)
    depth = np.zeros((8, 16), np.float32)
    depth[3, 14] = 2.0  # u = 14, v = 3
    pts, valid = geometry.depth_to_points(depth, k, np.eye(4, dtype=np.float32), np.zeros(3, np.float32))
    np.testing.assert_allclose(pts[3, 14], [(14 - 10) * 2 / 100, (3 - 5) * 2 / 50, 2.0], rtol=1e-6)
    assert int(valid.sum()) == 1


def test_bad_depth_is_invalid_and_finite():
    depth = np.array([[np.nan, np.inf, -np.inf, 0.0, -1.0, 5.0, 1.0]], np.float32)
    pts, valid = geometry.depth_to_points(depth, np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32),
                                          np.zeros(3, np.float32), far_clip=3.0)
    np.testing.assert_array_equal(valid[0], [False] * 6 + [True])
    assert bool(jnp.all(jnp.isfinite(pts)))
    np.testing.assert_array_equal(pts[0, :6], 0.0)


def test_ee_pose_frame_rotates_into_end_effector_axes():
    depth = np.full((4, 4), 1.0, np.float32)
    k = np.array([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]], np.float32)
    ee = np.array([0.2, -0.1, 0.4], np.float32)
    yaw = 0.7
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]], np.float32)
    p_t, _ = geometry.depth_to_points(depth, k, np.eye(4, dtype=np.float32), ee)
    p_r, _ = geometry.depth_to_points(depth, k, np.eye(4, dtype=np.float32), ee, rot, frame="ee_pose")
    np.testing.assert_allclose(np.asarray(p_r), np.asarray(p_t) @ rot, atol=1e-6)  # R^T p per point
    np.testing.assert_allclose(np.linalg.norm(p_r, axis=-1), np.linalg.norm(p_t, axis=-1), rtol=1e-5)
    with pytest.raises(ValueError, match="ee_rot"):
        geometry.depth_to_points(depth, k, np.eye(4), ee, frame="ee_pose")


def test_workspace_crop_invalidates_outside_points():
    from geovla_jax.shared.transforms import point_map

    depth = np.array([[0.1, 2.0]], np.float32)       # K = I at u = 0, 1: points (0, 0, 0.1) and (2, 0, 2)
    args = (depth, np.arange(2), np.arange(1), np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32),
            np.zeros(3, np.float32))
    p, v = point_map(*args, workspace=((-1, -1, -1), (1, 1, 1)))
    np.testing.assert_array_equal(v, [[True, False]])
    np.testing.assert_array_equal(p[0, 1], 0.0)
    np.testing.assert_allclose(p[0, 0], [0.0, 0.0, 0.1])
    assert point_map(*args)[1].all()                 # no workspace: no crop

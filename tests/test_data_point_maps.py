"""The tf.data point map equals the jnp (on-device) one, which is geometry.depth_to_points + crop."""

import numpy as np
import pytest

tf = pytest.importorskip("tensorflow")

from geovla_jax import geometry  # noqa: E402
from geovla_jax.data import point_maps  # noqa: E402


def _frames(batch, height, width, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 2.5, (batch, height, width)).astype(np.float32)
    flat = depth.reshape(batch, -1)
    for col, value in enumerate([np.nan, np.inf, -np.inf, 0.0, -0.3, 3.5]):   # all invalid
        flat[:, col * 7] = value
    k = np.array([[30.0, 0, (width - 1) / 2], [0, 28.0, (height - 1) / 2], [0, 0, 1]], np.float32)
    ext = np.stack([np.asarray(geometry.look_at(rng.uniform(-1, 1, 3) + [0, 0, 1.5], [0, 0, 0])) for _ in range(batch)])
    ee = rng.uniform(-0.3, 0.3, (batch, 3)).astype(np.float32)
    angles = rng.uniform(-np.pi, np.pi, (batch, 3)).astype(np.float32)
    return depth, np.tile(k, (batch, 1, 1)), ext.astype(np.float32), ee, angles


@pytest.mark.parametrize("frame", ["ee_translation", "ee_pose"])
@pytest.mark.parametrize("height,width,size", [(12, 12, 12), (20, 18, 8), (10, 10, 24)])
def test_tf_point_map_equals_the_device_path_at_any_resize(tiny_config, frame, height, width, size):
    config = tiny_config.copy_and_resolve_references()
    config.model.pen.map_size = size
    config.model.point_frame = frame
    config.data.workspace_min, config.data.workspace_max = (-1.5, -1.5, -2.0), (1.5, 1.2, 2.0)
    d = config.data
    depth, k, ext, ee, angles = _frames(3, height, width)
    rot = np.stack([point_maps.rotation_tf(a, "euler_xyz").numpy() for a in angles])
    tf_out = [point_maps.points_tf(depth[i], k[i], ext[i], ee[i], rot[i], size=size, frame=frame,
                                   far_clip=d.far_clip, workspace_min=d.workspace_min, workspace_max=d.workspace_max)
              for i in range(3)]
    tf_points = np.stack([p.numpy() for p, _ in tf_out])
    tf_valid = np.stack([v.numpy() for _, v in tf_out])
    dev = point_maps.points_on_device({"depth": depth, "intrinsics": k, "extrinsics": ext, "ee_pos": ee,
                                       "ee_rot": rot, "image": np.zeros(3)}, config)
    assert set(dev) == {"image", "points", "point_valid"}
    np.testing.assert_array_equal(tf_valid, np.asarray(dev["point_valid"]))
    np.testing.assert_allclose(tf_points, np.asarray(dev["points"]), atol=2e-5)
    assert np.isfinite(tf_points).all() and 0 < tf_valid.mean() < 1
    np.testing.assert_array_equal(tf_points[~tf_valid], 0.0)


def test_same_size_map_is_exactly_geometry_depth_to_points():
    depth, k, ext, ee, _ = _frames(1, 10, 10)
    points, valid = point_maps.points_tf(depth[0], k[0], ext[0], ee[0], size=10, far_clip=3.0,
                                         workspace_min=(-9,) * 3, workspace_max=(9,) * 3)
    ref_points, ref_valid = geometry.depth_to_points(depth[0], k[0], ext[0], ee[0], far_clip=3.0)
    np.testing.assert_array_equal(valid.numpy(), np.asarray(ref_valid))
    np.testing.assert_allclose(points.numpy(), np.asarray(ref_points), atol=1e-5)


def test_euler_rotation_is_rz_ry_rx_and_axis_angle_matches_it():
    roll, pitch, yaw = 0.3, -0.7, 1.9
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    got = point_maps.rotation_tf(np.array([roll, pitch, yaw], np.float32), "euler_xyz").numpy()
    np.testing.assert_allclose(got, rz @ ry @ rx, atol=1e-6)
    quarter_z = point_maps.rotation_tf(np.array([0, 0, np.pi / 2], np.float32), "axis_angle").numpy()
    np.testing.assert_allclose(quarter_z, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    with pytest.raises(ValueError, match="ee_rot_format"):
        point_maps.rotation_tf(np.zeros(3, np.float32), "quaternion")

"""The one definition of each raw -> model transform: against references (jax.image.resize, scipy
rotations, a float64 back-projection), and the same numbers in numpy, jax.numpy and tf.data's namespace."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_points import reference_points
from scipy.spatial.transform import Rotation

from geovla_jax.shared import transforms
from geovla_jax.shared.errors import BatchError

tf = pytest.importorskip("tensorflow")
tnp = pytest.importorskip("tensorflow.experimental.numpy")


def _in_tf_graph(fn, *args):
    """fn(*args) traced by tf.function, as tf.data's map runs it; numpy out."""
    return tf.nest.map_structure(lambda t: t.numpy(), tf.function(fn, autograph=False)(*args))


# ---------------------------------------------------------------- resize

@pytest.mark.parametrize("source,target", [((16, 16), (32, 32)), ((32, 32), (16, 16)), ((20, 18), (8, 11)),
                                           ((256, 256), (224, 224)), ((5, 7), (12, 3)), ((9, 9), (9, 4))])
def test_resize_is_jax_antialiased_bilinear_in_every_namespace(source, target):
    rng = np.random.default_rng(sum(source) + sum(target))
    image = rng.integers(0, 256, (2,) + source + (3,)).astype(np.uint8)
    ref = np.asarray(jax.image.resize(image.astype(np.float32), (2,) + target + (3,), "bilinear", antialias=True))
    got = {"np": transforms.resize(image, *target),
           "jnp": np.asarray(jax.jit(lambda x: transforms.resize(x, *target))(image)),
           "tnp": _in_tf_graph(lambda x: transforms.resize(x, *target, xp=tnp), image)}
    for name, value in got.items():   # jax builds its kernel in float32: ~2e-5 relative error (255 levels)
        np.testing.assert_allclose(value, ref, atol=1e-2, rtol=0, err_msg=name)
    if target[0] == target[1]:
        want = np.clip(np.round(ref), 0, 255)
        out = transforms.resize_image(image, target[0])
        assert out.dtype == np.uint8 and out.shape == (2,) + target + (3,)
        diff = np.abs(out.astype(int) - want)
        tie = np.abs(ref - np.floor(ref) - 0.5) < 1e-2           # x.5 exactly (e.g. (a + 3b + 3c + d) / 8):
        assert diff.max() <= 1 and not diff[~tie].any()          # float order picks the side


def test_resize_taps_are_a_normalised_kernel_and_the_right_size_is_untouched():
    for source, target in [(7, 3), (3, 7), (256, 224), (10, 10)]:
        index, weight = transforms.resize_taps(source, target)
        assert index.shape == weight.shape and index.shape[0] == target
        assert index.min() >= 0 and index.max() < source and (weight >= 0).all()
        np.testing.assert_allclose(weight.sum(1), 1.0, atol=1e-6)
    index, weight = transforms.resize_taps(10, 10)             # same size: each pixel is itself
    np.testing.assert_array_equal(index[np.arange(10), weight.argmax(1)], np.arange(10))
    np.testing.assert_array_equal(weight.max(1), 1.0)
    image = np.random.default_rng(0).integers(0, 256, (4, 4, 3)).astype(np.uint8)
    np.testing.assert_array_equal(transforms.resize_image(image, 4), image)


# ---------------------------------------------------------------- rotation

@pytest.mark.parametrize("fmt", ["euler_xyz", "axis_angle"])
def test_rotation_is_scipys_in_every_namespace(fmt):
    angles = np.random.default_rng(0).uniform(-2, 2, (5, 3)).astype(np.float32)
    ref = (Rotation.from_euler("xyz", angles) if fmt == "euler_xyz" else Rotation.from_rotvec(angles)).as_matrix()
    got = {"np": transforms.rotation_matrix(angles, fmt),
           "jnp": np.asarray(jax.jit(lambda a: transforms.rotation_matrix(a, fmt))(angles)),
           "tnp": np.stack([_in_tf_graph(lambda a: transforms.rotation_matrix(a, fmt, xp=tnp), a) for a in angles])}
    for name, value in got.items():
        np.testing.assert_allclose(value, ref, atol=2e-6, err_msg=name)
    np.testing.assert_allclose(transforms.rotation_matrix(np.zeros(3), fmt), np.eye(3), atol=0)


def test_euler_is_rz_ry_rx_and_a_quarter_axis_angle_turn_is_exact():
    roll, pitch, yaw = 0.3, -0.7, 1.9
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(transforms.rotation_matrix(np.array([roll, pitch, yaw]), "euler_xyz"), rz @ ry @ rx,
                               atol=1e-6)
    np.testing.assert_allclose(transforms.rotation_matrix(np.array([0, 0, np.pi / 2]), "axis_angle"),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    with pytest.raises(ValueError, match="ee_rot_format"):
        transforms.rotation_matrix(np.zeros(3), "quaternion")


# ---------------------------------------------------------------- depth sampling and the point map

def test_depth_is_sampled_at_the_nearest_source_pixels_with_their_coordinates():
    depth = np.arange(20 * 18, dtype=np.float32).reshape(20, 18)
    for size in (8, 20, 50):
        rows = np.minimum(np.floor((np.arange(size) + 0.5) * 20 / size), 19).astype(int)
        cols = np.minimum(np.floor((np.arange(size) + 0.5) * 18 / size), 17).astype(int)
        got, u, v = transforms.sample_depth(depth[None], size)
        np.testing.assert_array_equal(got[0], depth[rows][:, cols])
        np.testing.assert_array_equal(u[0], cols)
        np.testing.assert_array_equal(v[0], rows)
        in_tf = _in_tf_graph(lambda d: transforms.sample_depth(d, size, xp=tnp), depth)
        for a, b in zip(in_tf, (got[0], u[0], v[0])):
            np.testing.assert_array_equal(a, b)


def _frames(batch, height, width, seed=0):
    from geovla_jax.shared import geometry

    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 2.5, (batch, height, width)).astype(np.float32)
    flat = depth.reshape(batch, -1)
    for col, value in enumerate([np.nan, np.inf, -np.inf, 0.0, -0.3, 3.5]):   # all invalid
        flat[:, col * 7] = value
    k = np.array([[30.0, 0, (width - 1) / 2], [0, 28.0, (height - 1) / 2], [0, 0, 1]], np.float32)
    ext = np.stack([np.asarray(geometry.look_at(rng.uniform(-1, 1, 3) + [0, 0, 1.5], [0, 0, 0]))
                    for _ in range(batch)])
    ee = rng.uniform(-0.3, 0.3, (batch, 3)).astype(np.float32)
    rot = Rotation.from_euler("xyz", rng.uniform(-np.pi, np.pi, (batch, 3))).as_matrix().astype(np.float32)
    return depth, np.tile(k, (batch, 1, 1)), ext.astype(np.float32), ee, rot


@pytest.mark.parametrize("frame", ["ee_translation", "ee_pose"])
@pytest.mark.parametrize("height,width,size", [(12, 12, 12), (20, 18, 8), (10, 10, 24)])
def test_point_map_of_sampled_depth_is_the_full_resolution_map_at_those_pixels(frame, height, width, size):
    """Sampling first with the pixels' own (u, v) gives the numbers of back-projecting every pixel and
    then picking rows and columns (the float64 reference), in numpy and inside jit."""
    lower, upper = np.array([-1.5, -1.5, -2.0]), np.array([1.5, 1.2, 2.0])
    depth, k, ext, ee, rot = _frames(3, height, width)
    sampled, u, v = transforms.sample_depth(depth, size)
    run = lambda xp, *a: transforms.point_map(*a, frame=frame, far_clip=3.0, workspace=(lower, upper), xp=xp)  # noqa: E731
    got = {"np": run(np, sampled, u, v, k, ext, ee, rot),
           "jnp": jax.device_get(jax.jit(lambda *a: run(jnp, *a))(sampled, u, v, k, ext, ee, rot))}
    rows, cols = v[0].astype(int), u[0].astype(int)
    for name, (points, valid) in got.items():
        assert points.shape == (3, size, size, 3) and np.isfinite(points).all()
        for b in range(3):
            ref, ref_valid = reference_points(depth[b], k[b], ext[b], ee[b], rot[b], frame, 3.0, lower, upper)
            np.testing.assert_array_equal(valid[b], ref_valid[rows][:, cols], err_msg=name)
            np.testing.assert_allclose(points[b], ref[rows][:, cols], atol=2e-5, err_msg=name)
        assert 0 < valid.mean() < 1
        np.testing.assert_array_equal(points[~valid], 0.0)


def test_a_broken_camera_or_no_depth_gives_all_invalid_finite_points(tiny_config):
    depth, k, ext, ee, rot = _frames(2, 8, 8)
    k[0, 0, 0] = np.nan
    ext[1, 0, 3] = np.inf
    points, valid = transforms.point_map(depth, np.arange(8), np.arange(8), k, ext, ee, rot)
    assert not valid.any() and np.isfinite(points).all() and not points.any()
    image = np.zeros((2, 32, 32, 3), np.uint8)
    batch = transforms.raw_inputs(tiny_config, image)            # an RGB-only frame
    inputs = transforms.model_inputs(batch, tiny_config)
    p = tiny_config.model.pen.map_size
    assert inputs["points"].shape == (2, p, p, 3) and not inputs["point_valid"].any() and not inputs["points"].any()
    with pytest.raises(BatchError, match=r"missing \['depth'"):
        transforms.model_inputs({k: v for k, v in batch.items() if k != "depth"}, tiny_config)
    with pytest.raises(ValueError, match="ee_rot"):
        transforms.point_map(depth, np.arange(8), np.arange(8), k, ext, ee, frame="ee_pose")


def test_a_tf_data_frame_gets_the_fields_of_the_in_memory_and_policy_batch(tiny_config):
    """raw_inputs per frame in tf (the loader) = on a batch in numpy (in-memory) = in jax (the policy)."""
    config = tiny_config.copy_and_resolve_references()
    config.model.point_frame = "ee_pose"
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (3, 20, 18, 3)).astype(np.uint8)
    depth, k, ext, ee, _ = _frames(3, 20, 18)
    angles = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
    args = (image, depth, k, ext, ee, angles)
    batched = transforms.raw_inputs(config, *args, ee_rot_format="axis_angle", xp=np)
    in_jax = jax.device_get(jax.jit(lambda *a: transforms.raw_inputs(config, *a, ee_rot_format="axis_angle"))(*args))
    frames = [_in_tf_graph(lambda *a: transforms.raw_inputs(config, *a, ee_rot_format="axis_angle", xp=tnp),
                           *(x[i] for x in args)) for i in range(3)]
    assert set(batched) == set(transforms.GEOMETRY_KEYS) | {"image"}
    for key, value in batched.items():
        in_tf = np.stack([f[key] for f in frames])
        for name, other in (("tf frames", in_tf), ("jax", in_jax[key])):
            assert other.shape == value.shape and other.dtype == value.dtype, (key, name)
            if key == "image":
                assert np.abs(other.astype(int) - value).max() <= 1, name
            else:
                np.testing.assert_allclose(other, value, atol=1e-6, rtol=0, err_msg=f"{key} {name}")
    points = transforms.model_inputs(dict(batched), config)["point_valid"]
    assert points.shape == (3, 64, 64) and points.any()


def test_action_chunks_repeat_the_last_action_past_the_end_and_mask_it():
    step, length = np.array([0, 3, 5]), np.array([6, 6, 6])
    index, mask = transforms.action_chunk(step, length, 4)
    np.testing.assert_array_equal(index, [[0, 1, 2, 3], [3, 4, 5, 5], [5, 5, 5, 5]])
    np.testing.assert_array_equal(mask, [[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0]])
    in_tf = _in_tf_graph(lambda s, n: transforms.action_chunk(s, n, 4, xp=tnp), tf.constant(step), tf.constant(6,
                                                                                                            tf.int64))
    np.testing.assert_array_equal(in_tf[0], index)
    np.testing.assert_array_equal(in_tf[1], mask)

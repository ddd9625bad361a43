"""OpenVLA's LIBERO RLDS layout loads by config alone: as published (RGB only, the 2D baseline), extended
with depth and per-episode cameras, and mixed with a depth dataset (RGB-only rows train vl_only)."""

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from geovla_jax.shared import geometry  # noqa: E402
from geovla_jax.shared.batch import check_batch  # noqa: E402
from geovla_jax.data import order_plan, train_batches  # noqa: E402
from geovla_jax.shared.transforms import model_inputs  # noqa: E402
from geovla_jax.data.toy_episodes import camera_looking_down, intrinsics  # noqa: E402

H = 20  # OpenVLA's LIBERO images are 256 px; any size resizes to the model's


def _openvla_features(extended=True):
    f = tfds.features
    depth = {"depth": f.Tensor(shape=(H, H), dtype=np.uint16)} if extended else {}   # the extension: mm
    cameras = {"camera_intrinsics": f.Tensor(shape=(3, 3), dtype=np.float32),        # per episode
               "camera_extrinsics": f.Tensor(shape=(4, 4), dtype=np.float32)} if extended else {}
    return f.FeaturesDict({
        "steps": f.Dataset({
            "observation": f.FeaturesDict({
                "image": f.Image(shape=(H, H, 3), encoding_format="jpeg"),
                "wrist_image": f.Image(shape=(H, H, 3), encoding_format="jpeg"),
                "state": f.Tensor(shape=(8,), dtype=np.float32),        # eef pos, axis-angle, 2 fingers
                "joint_state": f.Tensor(shape=(7,), dtype=np.float32),
                **depth,
            }),
            "action": f.Tensor(shape=(7,), dtype=np.float32),
            "discount": f.Scalar(dtype=np.float32), "reward": f.Scalar(dtype=np.float32),
            "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_),
            "is_terminal": f.Scalar(dtype=np.bool_),
            "language_instruction": f.Text(),
        }),
        "episode_metadata": f.FeaturesDict({"file_path": f.Text(), **cameras}),
    })


def _episode(i, n, extended=True):
    rng = np.random.default_rng(i)
    state = np.zeros((n, 8), np.float32)
    state[:, :3] = [0.05 * i, -0.02, 0.1]
    state[:, 5] = np.pi / 2            # axis-angle: a quarter turn about z
    state[:, 6:] = rng.uniform(0, 0.04, (n, 2))
    depth = np.full((n, H, H), 900, np.uint16)
    depth[:, 0, 0] = 0                 # no return
    steps = {
        "observation": {"image": rng.integers(0, 255, (n, H, H, 3), dtype=np.uint8),
                        "wrist_image": rng.integers(0, 255, (n, H, H, 3), dtype=np.uint8),
                        "state": state, "joint_state": rng.normal(size=(n, 7)).astype(np.float32),
                        "depth": depth},
        "action": np.concatenate([rng.normal(0, 0.3, (n, 6)), np.sign(rng.normal(size=(n, 1)))], 1).astype(np.float32),
        "discount": np.ones(n, np.float32), "reward": np.zeros(n, np.float32),
        "is_first": np.arange(n) == 0, "is_last": np.arange(n) == n - 1, "is_terminal": np.arange(n) == n - 1,
        "language_instruction": ["put the bowl on the plate"] * n,
    }
    meta = {"file_path": f"demo_{i}.hdf5", "camera_intrinsics": intrinsics(H, 24.0),
            "camera_extrinsics": camera_looking_down(1.2)}
    if not extended:
        del steps["observation"]["depth"], meta["camera_intrinsics"], meta["camera_extrinsics"]
    return f"{i}", {"steps": steps, "episode_metadata": meta}


def _write(root, extended, lengths):
    tfds.dataset_builders.store_as_tfds_dataset(
        name="libero_spatial_no_noops", version="1.0.0", data_dir=str(root), features=_openvla_features(extended),
        split_datasets={"train": [_episode(i, n, extended) for i, n in enumerate(lengths)]})
    return str(root)


@pytest.fixture(scope="module")
def openvla_dir(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("openvla"), True, [6, 4, 7])


@pytest.fixture(scope="module")
def published_dir(tmp_path_factory):
    """OpenVLA's layout as published, beside a GeoVLA-layout (depth) dataset: one data_dir for a mixture."""
    from toy_rlds import write_toy

    root = tmp_path_factory.mktemp("published")
    write_toy(root, "libero_spatial", (9, 14, 5, 20))
    return _write(root, False, [6, 4, 7, 11, 9])


def test_openvla_layout_with_episode_cameras_and_state_inputs_loads_by_config_alone(openvla_dir):
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source, c.data.data_dir = "rlds", openvla_dir
    c.data.datasets = (("libero_spatial_no_noops", 1.0),)
    c.train.global_batch = 4
    f = c.data.features
    f.intrinsics, f.extrinsics = "episode_metadata/camera_intrinsics", "episode_metadata/camera_extrinsics"
    f.ee_rot_format = "axis_angle"
    f.model_state = ("steps/observation/state[6:8]", "steps/observation/joint_state")
    c.model.state_dim = 9
    c.model.point_frame = "ee_pose"
    c.data.depth_scale = 0.001
    batches = list(train_batches.make_train_iterator(c, seed=0, epochs=1, shuffle=False, with_frame_ids=True))
    assert sum(len(b["image"]) for b in batches) == 17
    first = batches[0]
    check_batch(first, c)
    first = dict(first, **model_inputs(first, c))
    assert np.isfinite(first["state"]).all() and np.abs(first["state"]).max() > 0.1
    # Frame 0 of episode 0: reference from geometry at full resolution, then the map's pixel choice.
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    depth = np.full((H, H), 0.9, np.float32)
    depth[0, 0] = 0
    ref, ref_valid = geometry.depth_to_points(depth, intrinsics(H, 24.0), camera_looking_down(1.2),
                                              np.array([0.0, -0.02, 0.1], np.float32), rot, frame="ee_pose")
    rows = np.minimum(np.floor((np.arange(64) + 0.5) * H / 64), H - 1).astype(int)
    np.testing.assert_allclose(first["points"][0], np.asarray(ref)[rows][:, rows], atol=2e-5)
    np.testing.assert_array_equal(first["point_valid"][0], np.asarray(ref_valid)[rows][:, rows])
    assert not first["point_valid"][0, 0, 0]


def test_openvla_layout_as_published_trains_the_2d_baseline_and_depth_is_never_read(published_dir):
    from geovla_jax.configs import libero

    c = libero.get_config("openvla")                  # 2D baseline, *_no_noops, axis-angle, no depth
    c.data.data_dir, c.train.global_batch = published_dir, 4
    batches = list(train_batches.make_train_iterator(c, seed=0, epochs=1, shuffle=False))
    assert sum(len(b["image"]) for b in batches) == 37
    for b in batches[:-1]:
        check_batch(b, c)
        b = model_inputs(b, c)
        assert not b["has_points"].any() and not b["point_valid"].any() and not b["points"].any()
    assert set(order_plan.make_plan(c, seed=0).sources[0].fields) == {"image", "action", "instruction"}


def test_a_dataset_without_the_depth_the_config_needs_is_named_with_the_missing_feature(published_dir):
    from geovla_jax.configs import libero
    from geovla_jax.data.rlds import DatasetError

    c = libero.get_config("tiny")
    c.data.source, c.data.data_dir = "rlds", published_dir
    c.data.datasets = (("libero_spatial_no_noops", 1.0),)   # the default (GeoVLA) layout expects depth
    with pytest.raises(DatasetError, match=r"dataset 'libero_spatial_no_noops' has no feature "
                                           r"'steps/observation/depth' \(role 'depth'\).*layout with depth=''"):
        train_batches.make_train_iterator(c, seed=0)


def _mixture(published_dir):
    from tiny_slim import slim_tiny_config

    c = slim_tiny_config()
    c.data.source, c.data.data_dir = "rlds", published_dir
    c.data.datasets = (("libero_spatial", 1.0), ("libero_spatial_no_noops", 1.0, "openvla"))
    c.data.shuffle_buffer = 32
    return c


def test_mixed_rgb_only_rows_carry_no_point_map(published_dir):
    c = _mixture(published_dir)
    batch = next(train_batches.make_train_iterator(c, seed=0, with_frame_ids=True))
    depth_rows = batch["dataset_index"] == 0
    np.testing.assert_array_equal(batch["has_points"], depth_rows)
    assert depth_rows.sum() == len(depth_rows) // 2          # weights 1:1, rows per step fixed
    p = c.model.pen.map_size
    assert batch["depth"].shape[1:] == (p, p) and not batch["depth"][~depth_rows].any()
    valid = model_inputs(batch, c)["point_valid"].reshape(len(depth_rows), -1)
    assert valid[depth_rows].any(1).all() and not valid[~depth_rows].any()


@pytest.mark.slow
def test_depth_and_rgb_only_datasets_train_together_from_one_config_on_two_process_shares(published_dir):
    """Both processes' rows (balanced frame shares of each dataset) make the global batch of the step."""
    import jax

    from geovla_jax.shared import parallel
    from geovla_jax.training.trainer import Trainer

    c = _mixture(published_dir)
    iters = [train_batches.make_train_iterator(c, seed=0, process_index=p, process_count=2) for p in range(2)]
    for shares in iters[0].plan.shares:
        sizes = [b - a for a, b in shares]
        assert max(sizes) - min(sizes) <= 1
    steps = [{k: np.concatenate([b[k] for b in rows]) for k in rows[0]} for rows in zip(*[
        [next(it) for _ in range(2)] for it in iters])]
    trainer = Trainer(c, parallel.make_mesh(c.train.mesh, jax.devices()[:1]))
    state = trainer.init_state(0)
    before = jax.device_get(state.params)
    for batch in steps:
        assert batch["has_points"].sum() == len(batch["has_points"]) // 2
        state, metrics = trainer.step(state, trainer.global_batch(batch))
        assert np.isfinite(float(metrics["loss"])) and float(metrics["finite"]) == 1.0
        assert float(metrics["frac_vl_only"]) >= 0.5             # every RGB-only row, plus some drawn ones
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before),
                                                        jax.tree.leaves(jax.device_get(state.params))))

"""The RLDS input pipeline on tiny datasets the tests write: chunks, statistics, shuffling, splits, points
(made from the batch by the train step's transform)."""

import json
import os

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from geovla_jax.shared.batch import check_batch  # noqa: E402
from geovla_jax.data import dataset_statistics, normalization, rlds, rlds_writer, train_batches  # noqa: E402
from geovla_jax.data.toy_episodes import FOCAL, SIZE, make_episode  # noqa: E402

LENGTHS = (5, 20, 3, 9)          # episode 1 is longer than a chunk, 2 shorter than a batch
BAD_DEPTH = {(0, 0): np.nan, (0, 1): np.inf, (0, 2): 0.0, (0, 3): -1.0, (0, 4): 5.0}   # far clip is 3 m
WIDE = 24                        # the depth (and image) resolution of the dataset "wide"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    episodes = [make_episode(i, n) for i, n in enumerate(LENGTHS)]
    for (r, c), value in BAD_DEPTH.items():
        episodes[3]["steps"]["observation"]["depth"][:, r, c] = value
    rlds_writer.write_rlds_dataset(episodes, data_dir=root, name="toy", image_shape=(SIZE, SIZE, 3),
                                   depth_shape=(SIZE, SIZE), image_encoding="png")
    other = [make_episode(10 + i, 6) for i in range(3)]
    rlds_writer.write_rlds_dataset(other, data_dir=root, name="other", image_shape=(SIZE, SIZE, 3),
                                   depth_shape=(SIZE, SIZE), image_encoding="jpeg", depth_encoding="zlib")
    wide = [make_episode(20 + i, 6, size=WIDE) for i in range(2)]
    rlds_writer.write_rlds_dataset(wide, data_dir=root, name="wide", image_shape=(WIDE, WIDE, 3),
                                   depth_shape=(WIDE, WIDE), image_encoding="png")
    return str(root)


def _config(data_dir, datasets=(("toy", 1.0),), batch=4):
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source = "rlds"
    c.data.data_dir = data_dir
    c.data.datasets = datasets
    c.train.global_batch = batch
    c.data.shuffle_buffer = 64
    return c


def _epoch(config, **kwargs):
    batches = list(train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False,
                                                     with_frame_ids=True, **kwargs))
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}, batches


def _source_of(image):
    """(episode, step) encoded in a toy frame's colour (constant images survive resizing exactly)."""
    return int(image[0, 0, 0]), int(image[0, 0, 1])


@pytest.fixture(scope="module")
def epoch(data_dir):
    return _epoch(_config(data_dir))


def test_batches_match_the_contract_and_every_frame_appears_once_per_epoch(data_dir, epoch):
    rows, batches = epoch
    config = _config(data_dir)
    for batch in batches:
        check_batch(batch, config)
    sources = sorted(_source_of(img) for img in rows["image"])
    assert sources == sorted((e, t) for e, n in enumerate(LENGTHS) for t in range(n))


def test_chunk_is_the_next_16_actions_with_last_repeated_and_masked_past_episode_end(data_dir, epoch):
    rows, _ = epoch
    stats = dataset_statistics.load_or_compute_statistics(_config(data_dir))["toy"]
    chunk = 16
    for i, image in enumerate(rows["image"]):
        ep, t = _source_of(image)
        raw = make_episode(ep, LENGTHS[ep])["steps"]["action"]
        index = t + np.arange(chunk)
        expected = raw[np.minimum(index, LENGTHS[ep] - 1)]
        np.testing.assert_allclose(rows["actions"][i], normalization.normalize_actions(expected, stats), atol=1e-6)
        np.testing.assert_array_equal(rows["action_mask"][i], index < LENGTHS[ep])
    assert rows["actions"].min() >= -1 and rows["actions"].max() <= 1
    assert set(np.unique(rows["actions"][..., -1])) == {-1.0, 1.0}


def test_statistics_equal_numpy_over_all_frames_and_are_cached_beside_the_dataset(data_dir):
    config = _config(data_dir)
    stats = dataset_statistics.load_or_compute_statistics(config)
    json.dumps(stats)
    actions = np.concatenate([make_episode(e, n)["steps"]["action"] for e, n in enumerate(LENGTHS)])
    s = stats["toy"]
    assert s["num_frames"] == sum(LENGTHS) and s["num_episodes"] == len(LENGTHS)
    np.testing.assert_allclose(s["action"]["q01"], np.quantile(actions, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["action"]["q99"], np.quantile(actions, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["action"]["mean"], actions.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s["action"]["std"], actions.std(0), rtol=1e-6, atol=1e-9)
    assert s["gripper"] == {"open": -1.0, "close": 1.0}
    cached = os.path.join(tfds.builder("toy", data_dir=data_dir).data_dir, dataset_statistics.STATS_FILE)
    with open(cached) as f:
        on_disk = json.load(f)
    assert on_disk == s
    on_disk["num_frames"] = -1           # a cache hit returns the file, not a recomputation
    with open(cached, "w") as f:
        json.dump(on_disk, f)
    assert dataset_statistics.load_or_compute_statistics(config)["toy"]["num_frames"] == -1
    config.data.gripper_close_is_max = False   # another mapping invalidates the cache
    assert dataset_statistics.load_or_compute_statistics(config)["toy"]["gripper"] == {"open": 1.0, "close": -1.0}
    os.remove(cached)


def _first(config, seed, n=3):
    it = train_batches.make_train_iterator(config, seed=seed, with_frame_ids=True)
    return [next(it) for _ in range(n)]


def test_same_seed_gives_identical_batches_and_another_seed_differs(data_dir):
    config = _config(data_dir)
    a, b, c = _first(config, 1), _first(config, 1), _first(config, 2)
    for x, y in zip(a, b):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)
    assert any((x["frame_id"] != z["frame_id"]).any() for x, z in zip(a, c))


def test_shuffle_mixes_episodes_and_departs_from_file_order(data_dir):
    config = _config(data_dir, batch=8)
    batches = _first(config, 3, n=4)
    frames = [_source_of(img) for b in batches for img in b["image"]]
    file_order = [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)][:len(frames)]
    assert frames != file_order
    episodes_per_batch = [len({_source_of(img)[0] for img in b["image"]}) for b in batches]
    assert max(episodes_per_batch) >= 3


def test_two_processes_split_the_frames_exactly_once_between_them(data_dir):
    config = _config(data_dir)
    shares = [_epoch(config, process_index=p, process_count=2)[0]["frame_id"] for p in range(2)]
    assert len(shares[0]) and len(shares[1])
    assert not set(shares[0]) & set(shares[1])
    assert sorted(np.concatenate(shares)) == sorted(_epoch(config)[0]["frame_id"])
    with pytest.raises(ValueError, match="not divisible"):
        train_batches.make_train_iterator(_config(data_dir, batch=5), seed=0, process_index=0, process_count=2)


def test_point_map_equals_hand_computed_points_and_bad_depth_is_masked(data_dir):
    from geovla_jax.shared.transforms import model_inputs

    config = _config(data_dir)
    config.data.workspace_max = (0.25, 1.0, 1.0)
    rows, _ = _epoch(config)
    rows.update(model_inputs(rows, config))             # what the train step makes of the batch
    assert np.isfinite(rows["points"]).all()
    cx = (SIZE - 1) / 2
    scale = config.model.pen.map_size // SIZE       # map 64 from depth 16: map pixel (i, j) <- (i//4, j//4)
    for i, image in enumerate(rows["image"]):
        ep, t = _source_of(image)
        for (r, c) in [(5, 2), (15, 15), (8, 0)]:
            # camera 1 m above the base looking down (base x = cam x, base y = -cam y), depth 0.8 m, so the
            # table point is at base z 0.2 = the end-effector height; the end-effector is at (0.01 t, 0, 0.2).
            x, y = (c - cx) * 0.8 / FOCAL, (r - cx) * 0.8 / FOCAL
            expected = np.array([x - 0.01 * t, -y, 0.0], np.float32)
            point = rows["points"][i, r * scale, c * scale]
            inside = expected[0] <= 0.25
            assert rows["point_valid"][i, r * scale, c * scale] == inside
            np.testing.assert_allclose(point, expected if inside else 0.0, atol=1e-6)
        bad = [(r, c) for (r, c) in BAD_DEPTH]
        for r, c in bad:
            assert rows["point_valid"][i, r * scale, c * scale] == (ep != 3)
            if ep == 3:
                np.testing.assert_array_equal(rows["points"][i, r * scale, c * scale], 0.0)


def test_datasets_of_other_depth_resolutions_batch_together_each_row_back_projecting_its_own_pixels(data_dir):
    from reference_points import reference_points

    from geovla_jax.shared.transforms import model_inputs

    config = _config(data_dir, datasets=(("toy", 1.0), ("wide", 1.0)), batch=8)
    batch = next(train_batches.make_train_iterator(config, seed=0, with_frame_ids=True))
    check_batch(batch, config)
    inputs = model_inputs(batch, config)
    d, p = config.data, config.model.pen.map_size
    assert set(batch["dataset_index"]) == {0, 1}
    for i, image in enumerate(batch["image"]):
        ep, t = _source_of(image)
        size = WIDE if ep >= 20 else SIZE
        pick = np.minimum(((np.arange(p) + 0.5) * size / p).astype(int), size - 1)
        np.testing.assert_array_equal(batch["pixel_u"][i], pick)
        np.testing.assert_array_equal(batch["pixel_v"][i], pick)
        obs = make_episode(ep, 6 if ep >= 20 else LENGTHS[ep], size=size)["steps"]["observation"]
        depth = obs["depth"][t]
        for (r, c), value in BAD_DEPTH.items() if ep == 3 else ():
            depth[r, c] = value
        ref, ref_valid = reference_points(depth, obs["camera_intrinsics"][t], obs["camera_extrinsics"][t],
                                          obs["state"][t, :3], far_clip=d.far_clip, lower=np.array(d.workspace_min),
                                          upper=np.array(d.workspace_max))
        np.testing.assert_array_equal(inputs["point_valid"][i], ref_valid[pick][:, pick])
        np.testing.assert_allclose(inputs["points"][i], ref[pick][:, pick], atol=1e-5, rtol=0)


def test_weighted_mix_draws_datasets_in_proportion(data_dir):
    config = _config(data_dir, datasets=(("toy", 3.0), ("other", 1.0)), batch=16)
    it = train_batches.make_train_iterator(config, seed=0, with_frame_ids=True)
    index = np.concatenate([next(it)["dataset_index"] for _ in range(16)])
    assert abs((index == 1).mean() - 0.25) < 0.06
    stats = dataset_statistics.load_or_compute_statistics(config)
    assert stats["other"]["num_episodes"] == 3


def test_missing_feature_error_names_it_and_lists_the_dataset_features(data_dir):
    config = _config(data_dir)
    config.data.features.depth = "steps/observation/depth_m"
    with pytest.raises(rlds.DatasetError, match=r"no feature 'steps/observation/depth_m'.*steps/observation/depth"):
        train_batches.make_train_iterator(config, seed=0)


def test_wrong_feature_shape_error_names_feature_and_shapes(data_dir):
    config = _config(data_dir)
    config.data.features.ee_pos = "steps/observation/state[0:2]"
    with pytest.raises(rlds.DatasetError, match=r"steps/observation/state \(role 'ee_pos'\) has shape \(2,\)"):
        train_batches.make_train_iterator(config, seed=0)
    config = _config(data_dir)
    config.model.action_dim = 6
    with pytest.raises(rlds.DatasetError, match=r"steps/action .* shape \(7,\), expected \(6,\)"):
        train_batches.make_train_iterator(config, seed=0)


def test_empty_absent_or_stepless_dataset_is_a_clear_error(data_dir, tmp_path):
    from geovla_jax.data.rlds_writer import encode_episode

    features = rlds_writer.rlds_features((SIZE, SIZE, 3), (SIZE, SIZE))
    stepless = encode_episode(make_episode(0, 1), 0, image_shape=(SIZE, SIZE, 3), depth_shape=(SIZE, SIZE))
    stepless["steps"] = {k: v[:0] if k != "observation" else {o: a[:0] for o, a in v.items()}
                         for k, v in stepless["steps"].items()}
    tfds.dataset_builders.store_as_tfds_dataset(name="stepless", version="1.0.0", data_dir=str(tmp_path),
                                                features=features, split_datasets={"train": [("0", stepless)]})
    with pytest.raises(ValueError, match="'stepless': no steps"):   # else repeat() would spin forever
        train_batches.make_train_iterator(_config(str(tmp_path), datasets=(("stepless", 1.0),)), seed=0)
    with pytest.raises(rlds.DatasetError, match=r"'nothing' not found in data_dir .*'stepless'"):
        train_batches.make_train_iterator(_config(str(tmp_path), datasets=(("nothing", 1.0),)), seed=0)
    config = _config(data_dir)
    config.data.split = "validation"
    with pytest.raises(rlds.DatasetError, match=r"no split 'validation'; it has \['train'\]"):
        train_batches.make_train_iterator(config, seed=0)


def test_the_synthetic_source_keeps_the_contract(tiny_config):
    it = train_batches.make_train_iterator(tiny_config, seed=0, process_index=0, process_count=1)
    batch = next(it)
    check_batch(batch, tiny_config)
    stats = dataset_statistics.load_or_compute_statistics(tiny_config)      # synthetic actions are already normalised
    np.testing.assert_allclose(normalization.unnormalize_actions(batch["actions"], stats), batch["actions"],
                               atol=1e-6)

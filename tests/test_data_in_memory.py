"""The TensorFlow-free in-memory episode source against the tf.data pipeline on the same episodes."""

import numpy as np
import pytest

from geovla_jax.data import in_memory
from geovla_jax.data.rlds import DatasetError
from geovla_jax.data.toy_episodes import SIZE, make_episode

LENGTHS = (5, 20, 3, 9)


def _episodes():
    episodes = [make_episode(i, n, instruction=f"put block {i} in the bowl") for i, n in enumerate(LENGTHS)]
    rng = np.random.default_rng(0)
    for e in episodes:   # non-trivial end-effector orientation and depth, so rotations and points are tested
        obs = e["steps"]["observation"]
        obs["state"][:, 3:6] = rng.uniform(-0.6, 0.6, (len(obs["state"]), 3))
        obs["depth"] = rng.uniform(0.5, 1.2, obs["depth"].shape).astype(np.float32)
    episodes[3]["steps"]["observation"]["depth"][:, 0, 0] = np.nan
    return episodes


def _config(data_dir="", batch=4):
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source = "rlds"
    c.data.data_dir = data_dir
    c.data.datasets = (("toy", 1.0),)
    c.model.point_frame = "ee_pose"      # uses ee_rot, so the rotation conversion matters
    c.train.global_batch = batch
    return c


def _key(image):
    return int(image[0, 0, 0]), int(image[0, 0, 1])     # (episode, step) encoded by make_episode


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    pytest.importorskip("tensorflow_datasets")
    from geovla_jax.data import rlds_writer

    root = tmp_path_factory.mktemp("toy_rlds")
    rlds_writer.write_rlds_dataset(_episodes(), data_dir=root, name="toy", image_shape=(SIZE, SIZE, 3),
                                   depth_shape=(SIZE, SIZE), image_encoding="png")
    return str(root)


def _pipeline_frames(config):
    from geovla_jax.data import train_batches

    batches = list(train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False))
    frames = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    order = {_key(img): i for i, img in enumerate(frames["image"])}
    return frames, order


def test_batches_equal_the_tf_pipeline_frame_by_frame_and_so_do_the_statistics(written):
    from geovla_jax.data import dataset_statistics

    config = _config(written)
    tf_frames, tf_order = _pipeline_frames(config)
    source = in_memory.EpisodeSource(_episodes(), config, name="toy")
    assert len(source) == sum(LENGTHS) == len(tf_order)
    ours = source.batch(np.arange(len(source)))
    rows = [tf_order[_key(img)] for img in ours["image"]]
    assert sorted(rows) == list(range(len(source)))
    for k in ("image", "input_ids", "attention_mask", "action_mask"):
        np.testing.assert_array_equal(ours[k], tf_frames[k][rows], err_msg=k)
    for k in ("depth", "pixel_u", "pixel_v", "intrinsics", "extrinsics", "ee_pos", "ee_rot", "actions"):
        np.testing.assert_allclose(ours[k], tf_frames[k][rows], atol=2e-6, rtol=0, err_msg=k)
    assert set(ours) == set(tf_frames)
    want = dataset_statistics.load_or_compute_statistics(config)["toy"]
    got = source.statistics()["toy"]
    assert got.keys() == want.keys() and got["num_frames"] == want["num_frames"] == sum(LENGTHS)
    for part in ("action",):
        for stat, values in want[part].items():
            np.testing.assert_allclose(got[part][stat], values, rtol=1e-6, atol=1e-6, err_msg=stat)


def test_the_train_steps_point_map_is_the_episodes_own_depth_back_projected_at_the_map_pixels():
    """What the jitted step makes of a batch (in-memory or tf.data: the same fields, test above) equals a
    float64 back-projection of the episode's full-resolution depth, then the map's nearest pixels."""
    import jax
    from reference_points import reference_points
    from scipy.spatial.transform import Rotation

    from geovla_jax.shared import transforms

    config = _config()
    episodes = _episodes()
    source = in_memory.EpisodeSource(episodes, config, name="toy")
    raw = source.batch(np.arange(len(source)))
    inputs = jax.device_get(jax.jit(lambda b: transforms.model_inputs(b, config))(
        {k: raw[k] for k in transforms.GEOMETRY_KEYS + ("image",)}))
    assert "depth" not in inputs and set(inputs) == {"image", "points", "point_valid"}
    p, d = config.model.pen.map_size, config.data
    pick = np.minimum(((np.arange(p) + 0.5) * SIZE / p).astype(int), SIZE - 1)
    for i, image in enumerate(raw["image"]):
        e, t = _key(image)
        obs = episodes[e]["steps"]["observation"]
        rot = Rotation.from_euler("xyz", obs["state"][t, 3:6]).as_matrix()     # the layout's euler_xyz
        ref, ref_valid = reference_points(obs["depth"][t], obs["camera_intrinsics"][t], obs["camera_extrinsics"][t],
                                          obs["state"][t, :3], rot, "ee_pose", d.far_clip, np.array(d.workspace_min),
                                          np.array(d.workspace_max))
        np.testing.assert_array_equal(inputs["point_valid"][i], ref_valid[pick][:, pick])
        np.testing.assert_allclose(inputs["points"][i], ref[pick][:, pick], atol=1e-5, rtol=0)
        assert e != 3 or not inputs["point_valid"][i, 0, 0]          # episode 3's NaN pixel
    assert inputs["point_valid"].mean() > 0.5


def test_each_epoch_visits_every_frame_once_and_processes_split_the_global_batch():
    config = _config(batch=6)
    source = in_memory.EpisodeSource(_episodes(), config, name="toy")
    n = len(source)
    stream = source.batches(6, seed=3)
    seen = [_key(img) for _ in range(n // 6) for img in next(stream)["image"]]
    assert len(set(seen)) == len(seen) == (n // 6) * 6     # no repeats inside the first epoch
    again = [_key(img) for _ in range(n // 6) for img in next(source.batches(6, seed=3))["image"]][:6]
    assert again == seen[:6]                                 # the seed fixes the order
    other = next(source.batches(6, seed=4))
    assert [_key(img) for img in other["image"]] != seen[:6]
    halves = [next(source.batches(6, seed=3, process_index=p, process_count=2)) for p in range(2)]
    joined = np.concatenate([h["actions"] for h in halves])
    np.testing.assert_array_equal(joined, next(source.batches(6, seed=3))["actions"])
    with pytest.raises(ValueError, match="not divisible by process_count=4"):
        next(source.batches(6, seed=0, process_count=4))


def test_episodes_round_trip_through_npz_without_pickle(tmp_path):
    episodes = _episodes()
    path = str(tmp_path / "episodes.npz")
    assert in_memory.save_episodes(path, episodes) == len(episodes)
    back = in_memory.load_episodes(path)
    assert len(back) == len(episodes)
    for a, b in zip(episodes, back):
        assert b["steps"]["language_instruction"] == a["steps"]["language_instruction"]
        assert b["episode_metadata"]["suite"] == "test" and int(b["episode_metadata"]["task_id"]) == \
            a["episode_metadata"]["task_id"]
        for k, v in a["steps"]["observation"].items():
            np.testing.assert_array_equal(b["steps"]["observation"][k], v)
            assert b["steps"]["observation"][k].dtype == v.dtype
        np.testing.assert_array_equal(b["steps"]["action"], a["steps"]["action"])


def test_a_missing_or_misshaped_feature_is_named():
    config = _config()
    episodes = _episodes()
    del episodes[2]["steps"]["observation"]["depth"]
    with pytest.raises(DatasetError, match=r"episode 2 of 'toy': no feature 'steps/observation/depth'"):
        in_memory.EpisodeSource(episodes, config, name="toy")
    episodes = _episodes()
    episodes[0]["steps"]["action"] = episodes[0]["steps"]["action"][:, :6]
    with pytest.raises(DatasetError, match=r"episode 0 of 'toy': feature 'steps/action' has shape \(6,\) per step, expected \(7,\)"):
        in_memory.EpisodeSource(episodes, config, name="toy")


def test_in_memory_and_synthetic_batches_of_step_n_do_not_depend_on_the_start_step(tiny_config):
    from geovla_jax.data import synthetic

    config = _config(batch=6)
    source = in_memory.EpisodeSource(_episodes(), config, name="toy")
    stream = source.batches(6, seed=3, process_index=1, process_count=2)
    straight = [next(stream) for _ in range(12)]
    resumed = source.batches(6, seed=3, process_index=1, process_count=2, start_step=9)
    for want in straight[9:]:                    # step 9 starts inside an epoch (43 frames, 6 per step)
        got = next(resumed)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    state = source.data_state(6, seed=3)
    assert state["datasets"][0]["frames"] == len(source) and state == source.data_state(6, seed=3)
    a = [b["actions"] for _, b in zip(range(5), synthetic.synthetic_batches(tiny_config, 2, seed=1))]
    b = next(synthetic.synthetic_batches(tiny_config, 2, seed=1, start_step=4))
    np.testing.assert_array_equal(a[4], b["actions"])

"""The RLDS writer produces a real TFDS dataset whose contents round-trip exactly."""

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from geovla_jax.data import rlds_writer  # noqa: E402
from geovla_jax.data.toy_episodes import SIZE, make_episode  # noqa: E402


def _write(tmp_path, episodes, name="rt"):
    return rlds_writer.write_rlds_dataset(episodes, data_dir=tmp_path, name=name, image_shape=(SIZE, SIZE, 3),
                                          depth_shape=(SIZE, SIZE), image_encoding="png")


def test_written_episodes_read_back_identically_in_order(tmp_path):
    episodes = [make_episode(i, n) for i, n in enumerate([3, 5, 2])]
    episodes[1]["steps"]["observation"]["depth"][0, 0, 0] = np.nan
    path = _write(tmp_path, iter(episodes))
    builder = tfds.builder_from_directory(path)
    assert builder.info.splits["train"].num_examples == 3
    read = list(tfds.as_numpy(builder.as_dataset("train")))
    for src, got in zip(episodes, read):
        got_steps = list(got["steps"])
        obs = {k: np.stack([s["observation"][k] for s in got_steps]) for k in got_steps[0]["observation"]}
        for key, value in src["steps"]["observation"].items():
            np.testing.assert_array_equal(obs[key], value, err_msg=key)
        np.testing.assert_array_equal(np.stack([s["action"] for s in got_steps]), src["steps"]["action"])
        n = len(got_steps)
        assert [s["is_first"] for s in got_steps] == [True] + [False] * (n - 1)
        assert [s["is_last"] for s in got_steps] == [False] * (n - 1) + [True]
        assert {s["language_instruction"].decode() for s in got_steps} == {src["steps"]["language_instruction"]}
        assert got["episode_metadata"]["task_id"] == src["episode_metadata"]["task_id"]


def test_malformed_episode_error_names_episode_and_field(tmp_path):
    bad = make_episode(1, 4)
    bad["steps"]["observation"]["depth"] = bad["steps"]["observation"]["depth"][:, :8]
    with pytest.raises(rlds_writer.EpisodeFormatError, match=r"episode 1: steps/observation/depth"):
        _write(tmp_path, [make_episode(0, 3), bad], name="bad")
    missing = make_episode(0, 3)
    del missing["steps"]["observation"]["state"]
    with pytest.raises(rlds_writer.EpisodeFormatError, match=r"missing \['state'\]"):
        _write(tmp_path, [missing], name="missing")


def test_empty_episode_stream_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no episodes"):
        _write(tmp_path, [], name="empty")


def test_image_and_float_extras_round_trip_and_an_undeclared_one_is_named(tmp_path):
    """A second camera (LIBERO's eye-in-hand: libero/rerender.py) as an extra image, its depth and K as
    float extras."""
    rng = np.random.default_rng(0)
    episode = make_episode(0, 3)
    obs = episode["steps"]["observation"]
    obs["wrist_image"] = rng.integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
    obs["wrist_depth"] = rng.uniform(0.1, 1.0, (3, SIZE, SIZE)).astype(np.float32)
    kwargs = dict(data_dir=tmp_path, image_shape=(SIZE, SIZE, 3), depth_shape=(SIZE, SIZE), image_encoding="png",
                  image_extras={"wrist_image": (SIZE, SIZE, 3)}, observation_extras={"wrist_depth": (SIZE, SIZE)})
    path = rlds_writer.write_rlds_dataset([episode], name="extras", **kwargs)
    steps = list(next(iter(tfds.as_numpy(tfds.builder_from_directory(path).as_dataset("train"))))["steps"])
    for key in ("wrist_image", "wrist_depth"):
        np.testing.assert_array_equal(np.stack([s["observation"][key] for s in steps]), obs[key], err_msg=key)
    del kwargs["image_extras"]
    with pytest.raises(rlds_writer.EpisodeFormatError, match=r"unknown fields \['wrist_image'\]"):
        rlds_writer.write_rlds_dataset([episode], name="undeclared", **kwargs)

"""Where datasets and their caches live: any tf.io.gfile path, statistics keyed by the dataset's content."""

import json
import logging
import os

import numpy as np
import pytest

tf = pytest.importorskip("tensorflow")
pytest.importorskip("tensorflow_datasets")

from geovla_jax.data import dataset_statistics, tfds_dir, train_batches  # noqa: E402

LENGTHS = (5, 12, 7)


def _config(data_dir, name="toy"):
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source, c.data.data_dir, c.data.datasets = "rlds", data_dir, ((name, 1.0),)
    c.train.global_batch, c.data.shuffle_buffer = 4, 16
    return c


def _copy_tree(src: str, dst: str):
    """Copy a directory tree through gfile (works into filesystems os cannot see)."""
    tf.io.gfile.makedirs(dst)
    for name in tf.io.gfile.listdir(src):
        name = name.rstrip("/")
        if tf.io.gfile.isdir(f"{src}/{name}"):
            _copy_tree(f"{src}/{name}", f"{dst}/{name}")
        else:
            tf.io.gfile.copy(f"{src}/{name}", f"{dst}/{name}", overwrite=True)


def _epoch(config):
    batches = list(train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False, with_frame_ids=True))
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


def test_a_dataset_on_a_gfile_filesystem_reads_like_the_same_dataset_on_disk(tmp_path):
    from toy_rlds import write_toy

    from geovla_jax.training.loop import ConfigError, check_config

    write_toy(tmp_path, "toy", LENGTHS, shards=2)
    remote = "ram://tfds_storage_test"
    _copy_tree(str(tmp_path / "toy"), f"{remote}/toy")                  # before any cache is written
    assert not os.path.exists(remote) and not os.path.isdir(remote)    # os cannot see it, gfile can
    check_config(_config(remote))
    local, there = _epoch(_config(str(tmp_path))), _epoch(_config(remote))
    for key in local:
        np.testing.assert_array_equal(local[key], there[key], err_msg=key)
    assert len(there["image"]) == sum(LENGTHS)
    stats = json.loads(tfds_dir.read_text(f"{remote}/toy/1.0.0/{dataset_statistics.STATS_FILE}"))
    assert stats == dataset_statistics.load_or_compute_statistics(_config(str(tmp_path)))["toy"]
    a = next(train_batches.make_train_iterator(_config(remote), seed=3, start_step=40, with_frame_ids=True))
    b = next(train_batches.make_train_iterator(_config(str(tmp_path)), seed=3, start_step=40, with_frame_ids=True))
    np.testing.assert_array_equal(a["frame_id"], b["frame_id"])
    with pytest.raises(ConfigError, match="ram://nowhere"):
        check_config(_config("ram://nowhere"))


def test_statistics_of_a_dataset_regenerated_in_place_are_recomputed_with_a_warning(tmp_path, caplog):
    import shutil

    from toy_rlds import write_toy

    write_toy(tmp_path, "toy", LENGTHS)
    config = _config(str(tmp_path))
    assert dataset_statistics.load_or_compute_statistics(config)["toy"]["num_frames"] == sum(LENGTHS)
    version_dir = tmp_path / "toy" / "1.0.0"
    caches = {n: (version_dir / n).read_bytes() for n in os.listdir(version_dir) if n.startswith("geovla_")}
    assert len(caches) == 2                                   # statistics and index
    shutil.rmtree(tmp_path / "toy")                           # regenerated at the same path, caches kept
    write_toy(tmp_path, "toy", (4, 4), first_index=5)
    for name, content in caches.items():
        (version_dir / name).write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="geovla_jax.data.dataset_statistics"):
        stats = dataset_statistics.load_or_compute_statistics(config)["toy"]
    assert stats["num_frames"] == 8 and stats["num_episodes"] == 2
    assert "'toy' has changed since" in caplog.text and "recomputing" in caplog.text
    batch = next(train_batches.make_train_iterator(config, seed=0, with_frame_ids=True))
    assert {int(i[0, 0, 0]) for i in batch["image"]} <= {5, 6}          # the index was rebuilt too


def test_a_dataset_dir_that_cannot_hold_the_cache_uses_the_per_user_cache(tmp_path, monkeypatch):
    from toy_rlds import write_toy

    path = write_toy(tmp_path / "shared", "toy", LENGTHS)
    # occupied by directories: no file can be written
    for leaf in (dataset_statistics.STATS_FILE, dataset_statistics.INDEX_FILE):
        os.makedirs(os.path.join(path, leaf, "x"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "home_cache"))
    config = _config(str(tmp_path / "shared"))
    stats = dataset_statistics.load_or_compute_statistics(config)["toy"]
    cached = sorted(os.listdir(dataset_statistics.user_cache_dir()))
    assert len(cached) == 2 and all(f.startswith("toy_") for f in cached)   # statistics and index
    cached = os.path.join(dataset_statistics.user_cache_dir(), next(f for f in cached if not f.endswith(".index.json")))
    with open(cached) as f:
        assert json.load(f) == stats
    with open(cached, "w") as f:                              # the next run reads the per-user cache
        json.dump(dict(stats, num_frames=-1), f)
    assert dataset_statistics.load_or_compute_statistics(config)["toy"]["num_frames"] == -1
    assert len(list(train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False))) == 6
    assert not [f for f in os.listdir(path) if ".tmp" in f]   # failed writes leave nothing behind

"""Corrupt or truncated data met mid-training (after the statistics pass), under both policies of
config.data.bad_records: 'fail' (the default) names the dataset, shard and record; 'skip' masks their rows
and counts them, logging the same description. Each case damages a copy of one real TFDS dataset the way
a disk or a writer would (tests/corrupt_rlds.py) and reads it with the trainer's own iterator."""

import json
import logging
import os
import re
import shutil

import numpy as np
import pytest
from corrupt_rlds import drop_last_image, edit_record, flip_byte, garbage_image, shards, truncate
from toy_rlds import write_toy

from geovla_jax.configs import libero
from geovla_jax.shared.errors import DatasetError

LENGTHS = [5, 5, 5, 5]           # four episodes, two per shard
STEPS = 12                       # batches of 4 rows: every frame is drawn twice or more


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A toy dataset whose statistics and index are already cached (the pass before training)."""
    from geovla_jax.data import dataset_statistics
    root = tmp_path_factory.mktemp("clean")
    write_toy(root, "toy", LENGTHS, shards=2)
    dataset_statistics.load_or_compute_statistics(_config(str(root)))
    return root


def _config(data_dir, policy="fail"):
    config = libero.get_config("tiny")
    config.data.source, config.data.data_dir, config.data.datasets = "rlds", data_dir, (("toy", 1.0),)
    config.train.global_batch, config.data.shuffle_buffer, config.data.bad_records = 4, 4, policy
    return config


@pytest.fixture
def damaged(clean, tmp_path):
    """(data dir, the dataset's shard files) of a fresh copy of the clean dataset, to damage."""
    root = shutil.copytree(clean, tmp_path / "data")
    return str(root), shards(root / "toy" / "1.0.0")


def _read(data_dir, policy, steps=STEPS, **kwargs):
    """(the iterator, its batches) of `steps` steps."""
    from geovla_jax.data import train_batches
    it = train_batches.make_train_iterator(_config(data_dir, policy), seed=0, with_frame_ids=True, window_rows=64,
                                           **kwargs)
    return it, [next(it) for _ in range(steps)]


def _rows(batches):
    return [(f, bool(m.any()), bool(s)) for b in batches for f, m, s in zip(b["frame_id"], b["action_mask"], b["skipped"])]


def _assert_skipped(it, batches, record_prefix, *, records=0, frames=0):
    """The fault's rows are masked and marked, none of its frames is read, and the counts say so."""
    counts = it.skip_counts()
    assert counts["data/skipped_records"] == records and counts["data/skipped_frames"] == frames
    rows = _rows(batches)
    skipped = [r for r in rows if r[2]]
    assert skipped and counts["data/skipped_rows"] == len(skipped)
    assert all(not masked for _, masked, _ in skipped)                      # no action is trained on
    assert all(f.startswith(record_prefix) for f, _, _ in skipped)
    assert all(m for f, m, s in rows if not s)                              # the other rows are untouched
    return rows


CASES = {   # damage, the record at fault, what the error says
    "flipped-byte": (lambda s: flip_byte(s[1], 1), "toy-train.tfrecord-00001-of-00002__1", r"record 1: corrupted record"),
    "truncated-shard": (lambda s: truncate(s[1], 1), "toy-train.tfrecord-00001-of-00002__1", r"record 1: truncated record"),
    "arrays-of-other-lengths": (lambda s: edit_record(s[0], 0, drop_last_image), "toy-train.tfrecord-00000-of-00002__0",
                                r"record 0: the episode's steps/observation/image \(role 'image'\) does not have one "
                                r"entry per step of its action"),
}


def test_by_default_a_fault_stops_the_read_naming_dataset_shard_and_record(damaged):
    data_dir, files = damaged
    flip_byte(files[1], 1)
    with pytest.raises(DatasetError, match=r"^dataset 'toy': shard toy-train.tfrecord-00001-of-00002, record 1: "
                                           r"corrupted record at \d+\. With config.data.bad_records='fail' \(the "
                                           r"default\) training stops here; set config.data.bad_records='skip'"):
        _read(data_dir, "fail")


@pytest.mark.parametrize("case", CASES)
def test_an_unreadable_record_is_named_then_skipped_and_counted(damaged, case, caplog):
    """Under 'skip' the fault is logged with the description 'fail' raises (the same diagnosis)."""
    damage, record, message = CASES[case]
    data_dir, files = damaged
    damage(files)
    shard = record.split("__")[0]
    with caplog.at_level(logging.WARNING):
        it, batches = _read(data_dir, "skip")
    rows = _assert_skipped(it, batches, record + ":skipped", records=1)
    assert re.search(rf"skipping dataset 'toy': shard {shard}, {message}", caplog.text), caplog.text
    assert any(f.startswith(shard) and not s for f, _, s in rows) or case == "truncated-shard"


def test_an_image_that_does_not_decode_is_named_and_only_that_frame_is_skipped(damaged, caplog):
    data_dir, files = damaged
    edit_record(files[0], 1, garbage_image(2))
    with caplog.at_level(logging.WARNING):
        it, batches = _read(data_dir, "skip")
    assert "shard toy-train.tfrecord-00000-of-00002, record 1, step 2: jpeg::Uncompress failed" in caplog.text
    rows = _assert_skipped(it, batches, "toy-train.tfrecord-00000-of-00002__1:2", frames=1)
    assert any(f == "toy-train.tfrecord-00000-of-00002__1:3" and m for f, m, _ in rows)   # its episode trains on


def test_a_shard_deleted_after_the_statistics_pass_is_named_or_its_episodes_are_skipped(damaged):
    data_dir, files = damaged
    os.remove(files[1])
    with pytest.raises(DatasetError, match=r"lists 1 shard files that do not exist, e.g. .*tfrecord-00001-of-00002"):
        _read(data_dir, "fail", steps=0)
    it, batches = _read(data_dir, "skip")
    _assert_skipped(it, batches, "toy-train.tfrecord-00001-of-00002__", records=2)


def test_a_shard_deleted_mid_run_fails_naming_it(damaged):
    from geovla_jax.data import train_batches
    data_dir, files = damaged
    it = train_batches.make_train_iterator(_config(data_dir), seed=0, window_rows=64)
    next(it)
    os.remove(files[1])
    with pytest.raises(DatasetError, match=r"shard toy-train.tfrecord-00001-of-00002, record \d: .*(No such file|not found)"):
        for _ in range(STEPS):
            next(it)


def test_a_corrupt_shard_in_the_statistics_pass_is_named(clean, tmp_path):
    from geovla_jax.data import dataset_statistics
    root = tmp_path / "fresh"
    write_toy(root, "toy", LENGTHS, shards=2)                      # no cached statistics yet
    flip_byte(shards(root / "toy" / "1.0.0")[1], 0)
    with pytest.raises(DatasetError, match=r"statistics pass could not read shard .*tfrecord-00001-of-00002 at its "
                                           r"record 0: corrupted record"):
        dataset_statistics.load_or_compute_statistics(_config(str(root)))


def test_depth_with_nans_is_masked_in_the_point_map_never_propagated(tmp_path):
    """Not a fault: NaN depth is 'no return' (README); those points are invalid and finite."""
    from geovla_jax.data.toy_episodes import make_episode

    from geovla_jax.shared.transforms import model_inputs
    episodes = [make_episode(i, 5) for i in range(2)]
    episodes[1]["steps"]["observation"]["depth"][:, :8] = np.nan          # half of every frame of episode 1
    write_toy(tmp_path, "toy", [5, 5], episodes=episodes)
    config = _config(str(tmp_path))
    _, batches = _read(str(tmp_path), "fail", steps=4)
    seen = 0
    for b in batches:
        inputs = model_inputs(b, config)
        assert np.isfinite(inputs["points"]).all() and np.isfinite(b["actions"]).all()
        nan_rows = np.isnan(b["depth"]).any(axis=(1, 2))
        seen += int(nan_rows.sum())
        for row in np.flatnonzero(nan_rows):
            valid = inputs["point_valid"][row]
            assert 0 < valid.sum() < valid.size                          # the NaN half is invalid, the rest is not
    assert seen > 0


def test_the_skip_list_survives_a_resume_and_the_batches_are_the_uninterrupted_ones(damaged):
    """Skipping replaces rows, never drops them: the order stays a function of (seed, step), and a run
    resumed with its checkpoint's list of skipped records draws what an uninterrupted one draws."""
    data_dir, files = damaged
    flip_byte(files[1], 1)
    edit_record(files[0], 1, garbage_image(2))
    it, straight = _read(data_dir, "skip")
    saved = json.loads(json.dumps(it.skips.to_json(it.plan.sources)))     # as the checkpoint keeps it
    resumed_it, resumed = _read(data_dir, "skip", steps=STEPS // 2, start_step=STEPS // 2, skipped=saved)
    for a, b in zip(straight[STEPS // 2:], resumed):
        assert list(a["frame_id"]) == list(b["frame_id"])
        for key in ("image", "depth", "actions", "action_mask", "skipped"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert resumed_it.skip_counts()["data/skipped_records"] == 1
    assert resumed_it.skip_counts()["data/skipped_frames"] == 1


class _StopAfter:
    """The loop's stop protocol (a StopSignal's `received`), set after `steps` steps."""

    def __init__(self, steps):
        self.left = steps

    @property
    def received(self):
        self.left -= 1
        return "test stop" if self.left <= 0 else None


@pytest.mark.slow
def test_training_with_skips_counts_them_in_metrics_records_them_in_checkpoints_and_resumes(damaged, tmp_path,
                                                                                          caplog):
    """The loop's side: counts in metrics.jsonl, the list in each checkpoint, and a resume that starts
    from that list (nothing rediscovered, the counts carried on). Same train settings as
    test_disk_faults.py, so the loop's kept Trainer serves both."""
    from tiny_slim import slim_tiny_config

    from geovla_jax import checkpoints
    from geovla_jax.training import loop
    data_dir, files = damaged
    flip_byte(files[1], 1)
    edit_record(files[0], 1, garbage_image(2))
    config = slim_tiny_config()
    config.data.source, config.data.data_dir, config.data.datasets = "rlds", data_dir, (("toy", 1.0),)
    config.data.shuffle_buffer, config.data.bad_records = 4, "skip"
    config.train.steps, config.train.ckpt_every, config.train.log_every = 3, 1, 1
    workdir = str(tmp_path / "run")
    loop.train(config, workdir, stop=_StopAfter(2), progress=False)
    ckpt = checkpoints.Checkpointer(workdir, config)
    try:
        saved = ckpt.read_data(2)["skipped"]
    finally:
        ckpt.close()
    assert [r[:2] for r in saved["records"]["toy"]] == [["toy-train.tfrecord-00001-of-00002", 1]]
    assert [f for f, _ in saved["frames"]["toy"]] == ["toy-train.tfrecord-00000-of-00002__1:2"]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        loop.train(config, workdir, progress=False)
    assert "resumed from step 2" in caplog.text and "skipping" not in caplog.text    # the list came along
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(r["data/skipped_records"] == 1 and r["data/skipped_frames"] == 1 for r in rows)
    assert rows[-1]["data/skipped_rows"] > 0

"""The data order: shares by frames, a stream that follows data/order.py exactly, O(1) exact resume."""

import numpy as np
import pytest

from geovla_jax.data import order

LENGTHS = (20, 7, 33, 2, 15, 41, 5, 9)      # 4 shards of 2 episodes; very different lengths
UNEVEN = (20, 7, 33)                         # the example: by episode count, shares were 53 / 7 frames
SMALL = (6, 6, 6)


# ------------------------------------------------------------------ the definition (numpy only)

def test_shares_cover_every_frame_once_with_sizes_within_one_frame():
    for total, count in [(60, 2), (61, 3), (132, 7), (5, 5)]:
        cuts = order.shares(total, count)
        sizes = [b - a for a, b in cuts]
        assert max(sizes) - min(sizes) <= 1 and cuts[0][0] == 0 and cuts[-1][1] == total
        assert all(cuts[i][1] == cuts[i + 1][0] for i in range(count - 1))


def test_rows_per_step_fill_the_batch_and_follow_the_weights_at_any_step():
    weights = np.array([0.5, 0.3, 0.2])
    for step in [0, 1, 7, 999, 123_456]:
        rows = order.rows_of_step(step, weights, 10)
        assert len(rows) == 10 and (np.diff(rows) >= 0).all()
        np.testing.assert_array_equal(order.consumed(step + 1, weights, 10) - order.consumed(step, weights, 10),
                                      np.bincount(rows, minlength=3))
        drawn = order.consumed(step, weights, 10)
        assert drawn.sum() == 10 * step and (np.abs(drawn - 10 * step * weights) < 1).all()
    thirds = [order.rows_of_step(s, [1 / 3, 2 / 3], 4) for s in range(3)]
    assert sum((r == 0).sum() for r in thirds) == 4     # 12 rows, a third of them from dataset 0


def _share_order(share=(0, sum(LENGTHS)), block=16, seed=0):
    files = [LENGTHS[i:i + 2] for i in range(0, len(LENGTHS), 2)]
    return order.ShareOrder(files, share, seed=seed, key=(7, 0), block=block)


def test_each_epoch_reads_every_frame_of_a_share_once_file_by_file_in_a_seeded_file_order():
    cut = (30, 101)                                   # both ends cut an episode
    o = _share_order(cut)
    files = [LENGTHS[i:i + 2] for i in range(0, len(LENGTHS), 2)]
    canonical = [(f, r, t) for f, fl in enumerate(files) for r, n in enumerate(fl) for t in range(n)][slice(*cut)]
    orders = []
    for epoch in range(4):
        stream = [o.stream_frame(epoch * o.size + q) for q in range(o.size)]
        assert sorted(stream) == sorted(canonical)
        runs = [f for i, (f, _, _) in enumerate(stream) if i == 0 or stream[i - 1][0] != f]
        assert len(runs) == len(set(runs))             # each file read in one sequential run
        for f in runs:
            part = [x for x in stream if x[0] == f]
            assert part == sorted(part)                # records and steps in file order
        orders.append(runs)
    assert len({tuple(r) for r in orders}) > 1         # the file order changes with the epoch


def test_a_block_draws_a_seeded_permutation_of_consecutive_stream_positions():
    o = _share_order(block=16)
    stream = [o.stream_frame(q) for q in range(5 * 16)]
    for b in range(5):
        drawn = [o.frame(n) for n in range(16 * b, 16 * (b + 1))]
        assert sorted(drawn) == sorted(stream[16 * b:16 * (b + 1)]) and drawn != stream[16 * b:16 * (b + 1)]
    assert [o.frame(n) for n in range(40)] != [_share_order(seed=1).frame(n) for n in range(40)]
    unshuffled = order.ShareOrder([LENGTHS], (0, 50), seed=0, key=(7, 0), block=16, shuffle=False)
    assert [unshuffled.frame(n) for n in range(50)] == [unshuffled.stream_frame(n) for n in range(50)]


# ------------------------------------------------------------------ the tf.data stream

tfds = pytest.importorskip("tensorflow_datasets")

from geovla_jax.data import dataset_statistics, order_plan, train_batches  # noqa: E402


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    from toy_rlds import write_toy

    root = tmp_path_factory.mktemp("order")
    write_toy(root, "multi", LENGTHS, shards=4)
    write_toy(root, "uneven", UNEVEN)
    write_toy(root, "small", SMALL, first_index=10)
    return str(root)


def _config(data_dir, datasets=(("multi", 1.0),), batch=4, buffer=16):
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source, c.data.data_dir, c.data.datasets = "rlds", data_dir, datasets
    c.train.global_batch, c.data.shuffle_buffer = batch, buffer
    return c


def _expected_ids(plan, step):
    """frame_id of every row of `step` by the numpy definition."""
    ids, drawn = [], order.consumed(step, plan.weights, plan.local_batch)
    for d in order.rows_of_step(step, plan.weights, plan.local_batch):
        f, r, t = plan.orders[d].frame(drawn[d])
        drawn[d] += 1
        ids.append(f"{plan.sources[d].split.files[f].rsplit('/', 1)[-1]}__{r}:{t}")
    return ids


FIRST_INDEX = {"multi": 0, "uneven": 0, "small": 10}   # write_toy's episode numbering per dataset


def _episode_of(plan, frame_id):
    """(episode index that write_toy painted into the image, step) of a frame id, through the index."""
    name, rest = frame_id.split("__")
    source = {s.name: s for s in plan.sources}[name.split("-train.")[0]]
    record, step = map(int, rest.split(":"))
    file = [f.rsplit("/", 1)[-1] for f in source.split.files].index(name)
    return FIRST_INDEX[source.name] + sum(source.split.shard_lengths[:file]) + record, step


def _take(it, n):
    return [next(it) for _ in range(n)]


def test_index_lists_files_and_episodes_in_the_order_tfds_reads_them(data_dir):
    stats = dataset_statistics.load_or_compute_statistics(_config(data_dir))["multi"]
    assert stats["num_frames"] == sum(LENGTHS)
    builder = tfds.builder("multi", data_dir=data_dir)
    read = builder.as_dataset(split="train", shuffle_files=False, read_config=tfds.ReadConfig(add_tfds_id=True))
    tfds_order = [(e["tfds_id"].numpy().decode(), int(e["steps"].cardinality())) for e in read]
    index = order_plan.make_plan(_config(data_dir), seed=0).indexes[0]
    ours = [(f"{name}__{r}", n) for name, lengths in zip(index["files"], index["episode_lengths"])
            for r, n in enumerate(lengths)]
    assert ours == tfds_order


def test_stream_follows_the_order_definition_and_rows_hold_the_frame_they_name(data_dir):
    config = _config(data_dir, datasets=(("multi", 3.0), ("small", 1.0)), batch=8, buffer=24)
    it = train_batches.make_train_iterator(config, seed=5, with_frame_ids=True)
    for step, batch in enumerate(_take(it, 12)):
        assert list(batch["frame_id"]) == _expected_ids(it.plan, step)
        for image, frame_id in zip(batch["image"], batch["frame_id"]):
            assert (int(image[0, 0, 0]), int(image[0, 0, 1])) == _episode_of(it.plan, frame_id)


def test_resuming_at_step_n_yields_exactly_the_uninterrupted_batches(data_dir):
    config = _config(data_dir, datasets=(("multi", 3.0), ("small", 1.0)), batch=8, buffer=24)
    straight = _take(train_batches.make_train_iterator(config, seed=5, with_frame_ids=True), 14)
    resumed = _take(train_batches.make_train_iterator(config, seed=5, with_frame_ids=True, start_step=9), 5)
    plan = order_plan.make_plan(config, seed=5)        # windows of 3 steps: a read plan per window
    windowed = _take(train_batches.Batches(config, plan, start_step=0, epochs=None, with_frame_ids=True,
                                           window_rows=24), 14)
    for a, b in zip(straight[9:] + straight, resumed + windowed):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _reads(config, start: int) -> dict:
    """What the reader pulls for the first two batches from `start`, per dataset, through the counters a
    test installs (training installs none); the batches are checked against the definition too."""
    import tensorflow as tf

    plan = order_plan.make_plan(config, seed=5)
    counters = {s.name: tf.Variable(tf.zeros([3], tf.int64), trainable=False) for s in plan.sources}
    it = train_batches.Batches(config, plan, start_step=start, epochs=None, with_frame_ids=True,
                               read_counters=counters)
    for step, batch in enumerate(_take(it, 2), start):
        assert list(batch["frame_id"]) == _expected_ids(plan, step)
    drawn = order.consumed(start, plan.weights, plan.local_batch)   # where each dataset's reader starts
    return {s.name: dict(zip(("segments", "records_skipped", "records"), counters[s.name].numpy().tolist()),
                         frames_skipped=int(drawn[d] - plan.orders[d].block_start(drawn[d])))
            for d, s in enumerate(plan.sources)}


def test_resume_at_step_5000_does_the_data_work_of_step_10_and_hits_the_definition(data_dir):
    config = _config(data_dir, datasets=(("multi", 3.0), ("small", 1.0)), batch=8, buffer=24)
    reads = {start: _reads(config, start) for start in (10, 5000)}
    # A replay would read 5000 * 8 frames (~1,800 episodes); the resumed reader skips records in one file
    # at most and frames within one block, and reads about as much at step 5000 as at step 10.
    for name, lengths, files in [("multi", LENGTHS, 4), ("small", SMALL, 1)]:
        per_file, block = len(lengths) // files, order_plan.make_plan(config, seed=5).orders[name == "small"].block
        for start in (10, 5000):
            r = reads[start][name]
            assert r["records_skipped"] <= per_file - 1 and r["frames_skipped"] < block
            assert r["records"] <= 2 * len(lengths) + per_file     # what the first batches + read-ahead need
        assert abs(reads[5000][name]["records"] - reads[10][name]["records"]) <= len(lengths) + per_file


def test_two_processes_own_equal_frame_shares_and_draw_every_frame_equally_often(data_dir):
    config = _config(data_dir, datasets=(("uneven", 1.0),), batch=6, buffer=10)
    for count in (2, 3):
        shares = [[f for b in train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False,
                                                                with_frame_ids=True, process_index=p,
                                                                process_count=count) for f in b["frame_id"]]
                  for p in range(count)]
        assert sorted(len(s) for s in shares) == [sum(UNEVEN) // count] * count
        assert sorted(f for s in shares for f in s) == sorted(
            f"uneven-train.tfrecord-00000-of-00001__{e}:{t}" for e, n in enumerate(UNEVEN) for t in range(n))
    # 2 processes x 2 rows x 30 steps = 2 epochs of each 30-frame share (3 whole blocks of 10 per epoch)
    config.train.global_batch = 4
    draws = [f for p in range(2) for b in _take(train_batches.make_train_iterator(
        config, seed=0, with_frame_ids=True, process_index=p, process_count=2), 30) for f in b["frame_id"]]
    counts = np.unique(draws, return_counts=True)[1]
    assert len(counts) == sum(UNEVEN) and (counts == 2).all()


def test_data_state_names_each_change_and_a_changed_order_refuses_to_resume(data_dir, tmp_path):
    import shutil

    from toy_rlds import write_toy

    shutil.copytree(f"{data_dir}/small", tmp_path / "small")
    config = _config(str(tmp_path), datasets=(("small", 1.0),))
    saved = order_plan.data_state(config, process_count=1)
    assert saved["datasets"][0]["frames"] == sum(SMALL) and order_plan.data_state_changes(saved, saved) == []
    assert order_plan.check_data_state(saved, order_plan.data_state(config, process_count=1)) == []
    config.seed = 1
    changes = order_plan.data_state_changes(saved, order_plan.data_state(config, process_count=2))
    assert "seed: 0 -> 1" in changes and "process_count: 1 -> 2" in changes
    assert "dataset 'small' shares: [[0, 18]] -> [[0, 9], [9, 18]]" in changes
    shutil.rmtree(tmp_path / "small")
    write_toy(tmp_path, "small", (6, 6, 7), first_index=10)             # regenerated in place
    config.seed = 0
    with pytest.raises(order_plan.DataOrderError, match=r"dataset 'small' fingerprint: content changed.*"
                                                        r"dataset 'small' frames: 18 -> 19.*allow_order_change"):
        order_plan.check_data_state(saved, order_plan.data_state(config, process_count=1))
    current = order_plan.data_state(config, process_count=1)
    assert len(order_plan.check_data_state(saved, current, allow_change=True)) == 3

"""The trainer's batches: RLDS datasets -> block-shuffled, decoded, mixed numpy batches (batch.py).

Per process and dataset: its share of the frames (equal by frame count, data/order.py) -> records read
file by file in a seeded file order -> action chunks per episode -> frames -> a seeded permutation
per block of M frames (the dataset's share of `data.shuffle_buffer` by weight; frames still undecoded)
-> decode + `transforms.raw_inputs` (resize, depth sampled at the PEN's grid, rotation; parallel,
deterministic); then the datasets mixed by a fixed rows-per-step rule -> batch of global_batch //
process_count rows -> prefetch -> numpy: tokenized prompts and normalised actions. The batch carries
depth, not point maps (batch.py): the train step makes them.

The order is a pure function of (seed, step) (data/order.py, resolved by data/order_plan.py):
`make_train_iterator(start_step=N)` yields exactly what an uninterrupted run yields from step N,
reading at most one file's records and one block's frames ahead of it, so resuming costs the same at
any N. This module only builds tf.data from that plan's numpy tables.

`config.data.source = 'synthetic'` yields `synthetic.synthetic_batches` instead (no TensorFlow needed).
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from geovla_jax.shared import transforms
from geovla_jax.data import bad_records, normalization, order
from geovla_jax.data.order_plan import Plan, make_plan, resolve_process
from geovla_jax.data.tokenizer import config_tokenizer
from geovla_jax.shared.errors import DatasetError

log = logging.getLogger(__name__)

def _tf_dataset(config, plan: Plan, *, start_step: int, stop_step: int | None, read_counters=None, skips=None):
    """tf.data batches of steps [start_step, stop_step) (None: until the finite epochs end). Every table
    the reader follows (segments, block permutations, rows per step) is computed here in numpy: no
    Python runs inside tf.data. read_counters: see Batches. skips: bad_records.Skips (rows replaced)."""
    import tensorflow as tf

    d = config.data
    parallel = d.num_parallel_calls
    active = [i for i, w in enumerate(plan.weights) if w > 0]
    start = order.consumed(start_step, plan.weights, plan.local_batch)
    if stop_step is None:      # finite epochs: enough steps for every dataset to run dry
        totals = np.array([o.size * (o.epochs or 0) for o in plan.orders])
        rates = np.maximum(plan.weights * plan.local_batch, 1e-9)
        stop_step = start_step + int(np.ceil((totals[active] / rates[active]).max())) + 2
        stops = [None] * len(plan.weights)
    else:
        stops = order.consumed(stop_step, plan.weights, plan.local_batch)
    streams = []
    for i in active:
        source = plan.sources[i]
        stop = None if stops[i] is None else int(stops[i])
        skipped = skips.of(source) if skips is not None else None
        ds = source.stream(plan.orders[i], int(start[i]), stop, parallel=parallel,
                           counter=(read_counters or {}).get(source.name), skips=skipped,
                           lengths=plan.indexes[i]["episode_lengths"])
        streams.append(ds.map(functools.partial(source.decode_frame, skips=skipped), deterministic=True,
                              num_parallel_calls=tf.data.AUTOTUNE if parallel < 0 else parallel))
    if len(streams) == 1:
        ds = streams[0]
    else:
        slot = np.full(len(plan.weights), -1, np.int64)
        slot[active] = np.arange(len(active))
        choices = slot[order.choices(start_step, stop_step, plan.weights, plan.local_batch)]
        ds = tf.data.Dataset.choose_from_datasets(streams, tf.data.Dataset.from_tensor_slices(choices),
                                                  stop_on_empty_dataset=False)
    ds = ds.batch(plan.local_batch, drop_remainder=all(o.epochs is None for o in plan.orders))
    options = tf.data.Options()
    options.deterministic = True
    return ds.prefetch(d.prefetch).with_options(options)


def _finish(raw, config, stats_list, tok, with_frame_ids):
    """numpy tf batch -> the batch form (batch.py): prompts tokenized, actions/state normalised per dataset."""
    m = config.model
    out = {k: raw[k] for k in ("image", "has_points") + transforms.GEOMETRY_KEYS}
    out["input_ids"], out["attention_mask"] = tok.encode_batch(list(raw["instruction"]), m.vlm.max_text_len)
    actions = np.empty(raw["actions"].shape, np.float32)
    state = np.empty(raw["state"].shape, np.float32) if "state" in raw else None
    for i, stats in enumerate(stats_list):
        rows = raw["dataset_index"] == i
        if rows.any():
            actions[rows] = normalization.normalize_actions(raw["actions"][rows], stats)
            if state is not None:
                state[rows] = normalization.normalize_state(raw["state"][rows], stats)
    out["actions"], out["action_mask"] = actions, raw["action_mask"]
    if state is not None:
        out["state"] = state
    if with_frame_ids:
        out["frame_id"] = np.asarray([f.decode() for f in raw["frame_id"]])
        out["dataset_index"] = raw["dataset_index"]
        out["skipped"] = raw["skipped"]
    return out


WINDOW_ROWS = 1 << 16      # rows per process whose read plan is laid out at once (tables of ~that many ints)


class Batches:
    """Iterator of this process's numpy batches of steps start_step, start_step + 1, ...

    The endless stream is served in windows of WINDOW_ROWS rows: each window is a tf.data pipeline
    built from numpy tables, started exactly where the previous one ended (the order being a pure
    function of the step, a window boundary is an ordinary O(1) resume).

    A read that fails is diagnosed (data/bad_records.py): under `data.bad_records='fail'` a DatasetError
    names the shard and record; under 'skip' the pipeline is rebuilt at the same step with the faulty
    records' rows replaced by masked placeholders, and `skips` / `skipped_rows` count them.

    read_counters: a test's hook to measure resume cost, {dataset name: tf.Variable int64 [3]} that the
    reader adds to as it pulls (rlds.RLDSSource.stream); None, as in training, puts no op in the reader.
    skips: what an earlier part of the run skipped (a resumed run's checkpoint has it), or None.
    until_step: the step the caller stops at, if known (a training run's last): the first window ends
    there instead of laying out tables for steps nobody draws.
    """

    def __init__(self, config, plan: Plan, *, start_step: int, epochs, with_frame_ids: bool,
                 window_rows: int = WINDOW_ROWS, tokenizer=None, read_counters=None, skips=None,
                 until_step: int | None = None):
        self.config, self.plan, self._with_ids, self._counters = config, plan, with_frame_ids, read_counters
        self._tok = tokenizer or config_tokenizer(config)
        self._window = None if epochs is not None else max(1, window_rows // plan.local_batch)
        if self._window is not None and until_step is not None and until_step > start_step:
            self._window = min(self._window, until_step - start_step)
        self.policy = bad_records.policy(config)
        self.skips = skips or bad_records.Skips()
        self.skipped_rows = 0
        for source in plan.sources:
            for fault in bad_records.missing_shard_faults(source):
                self._skip(source, fault)
        self._open(start_step)

    def _open(self, step: int):
        stop = None if self._window is None else step + self._window
        any_skips = self.skips.records or self.skips.frames
        self._dataset = _tf_dataset(self.config, self.plan, start_step=step, stop_step=stop,
                                    read_counters=self._counters, skips=self.skips if any_skips else None)
        self._batches, self._step, self._stop = self._dataset.as_numpy_iterator(), step, stop

    def __iter__(self):
        return self

    def __next__(self):
        if self._step == self._stop:
            self._open(self._stop)
        try:
            raw = next(self._batches)
        except StopIteration:
            raise
        except Exception as err:   # noqa: BLE001 - tf.errors.OpError and what tf.data wraps
            self._recover(err)
            return next(self)
        self._step += 1
        if "skipped" in raw:
            self.skipped_rows += int(np.sum(raw["skipped"]))
        return _finish(raw, self.config, self.plan.stats, self._tok, self._with_ids)

    def _recover(self, err):
        """After a failed read of the current step: name the faults, then stop or skip them and reopen."""
        import tensorflow as tf

        if not isinstance(err, tf.errors.OpError):
            raise err
        faults = bad_records.find_faults(self.plan, self._step, self.skips)
        if not faults:
            raise DatasetError(f"reading the batch of step {self._step} failed, and no record or frame of the "
                               f"datasets feeding it fails on its own: {bad_records._message(err)}") from err
        if self.policy == "fail":
            more = f" (and {len(faults) - 1} more faults in the data of this step)" if len(faults) > 1 else ""
            raise DatasetError(f"{faults[0].describe()}{more}. With config.data.bad_records='fail' (the default) "
                               "training stops here; set config.data.bad_records='skip' to train on with such "
                               "records masked out and counted (data/skipped_records in metrics.jsonl)") from err
        sources = {s.name: s for s in self.plan.sources}
        for fault in faults:
            self._skip(sources[fault.dataset], fault)
        self._open(self._step)

    def _skip(self, source, fault):
        log.warning("skipping %s (config.data.bad_records='skip'): its rows are masked out", fault.describe())
        self.skips.add(source, fault)

    def skip_counts(self) -> dict:
        """The counts metrics.jsonl gets: records and frames skipped so far, rows masked so far."""
        return dict(self.skips.counts(), **{"data/skipped_rows": float(self.skipped_rows)})


def make_train_iterator(config, *, seed, start_step=0, process_index=None, process_count=None, epochs=None,
                        shuffle=True, with_frame_ids=False, tokenizer=None, skipped=None,
                        window_rows: int = WINDOW_ROWS, until_step: int | None = None) -> Batches:
    """Iterator of numpy batches: this process's global_batch // process_count rows of global steps
    start_step, start_step + 1, ...; the batch of step s is the same whatever step the iterator started at.

    epochs=None repeats forever (training); epochs=k with shuffle=False reads each frame of this process's
    share k times in file order, keeping the last partial batch (evaluation; start_step must be 0).
    with_frame_ids adds `frame_id` ("<shard file>__<record>:<step>", ":skipped" for a skipped record's
    placeholder rows), `dataset_index` and `skipped` rows, for tests and debugging (strings: not for
    devices). tokenizer: the prompt tokenizer (default: the config's; a resumed run passes the one stored
    in its checkpoint). skipped: the JSON list of what the run has skipped so far (`Batches.skips.to_json`,
    saved with each checkpoint), under data.bad_records='skip'. window_rows, until_step: see Batches
    (tests of tiny datasets pass fewer rows, so that a window does not lay out thousands of epochs).
    """
    process_index, process_count = resolve_process(process_index, process_count)
    global_batch = config.train.global_batch
    if global_batch % process_count:
        raise ValueError(f"train.global_batch={global_batch} is not divisible by process_count={process_count}")
    if start_step < 0:
        raise ValueError(f"start_step must be >= 0, got {start_step}")
    local_batch = global_batch // process_count
    if config.data.source == "synthetic":
        from geovla_jax.data import synthetic

        return synthetic.synthetic_batches(config, local_batch, seed=seed, stream=(process_index,),
                                           start_step=start_step)
    if config.data.source != "rlds":
        raise ValueError(f"config.data.source must be 'rlds' or 'synthetic', got {config.data.source!r}"
                         + (" ('in_memory' batches are passed to train.train(data=...), see data/in_memory.py)"
                            if config.data.source == "in_memory" else ""))
    if epochs is not None and shuffle:
        raise ValueError("make_train_iterator: epochs=k reads in file order; pass shuffle=False with it")
    if epochs is not None and start_step:
        raise ValueError("make_train_iterator: start_step applies to the endless stream (epochs=None)")
    plan = make_plan(config, seed=seed, process_index=process_index, process_count=process_count,
                     shuffle=shuffle, epochs=epochs)
    return Batches(config, plan, start_step=start_step, epochs=epochs, with_frame_ids=with_frame_ids,
                   tokenizer=tokenizer, skips=bad_records.Skips.from_json(skipped, plan.sources),
                   window_rows=window_rows, until_step=until_step)

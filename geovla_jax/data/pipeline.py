"""The trainer's input pipeline: RLDS datasets -> block-shuffled, decoded, mixed numpy batches (batch.py).

Per process and dataset: its share of the frames (equal by frame count, data/order.py) -> records read
file by file in a seeded file order -> action chunks per episode -> frames -> a seeded permutation
per block of M frames (the dataset's share of `data.shuffle_buffer` by weight; frames still undecoded)
-> decode + `transforms.raw_inputs` (resize, depth sampled at the PEN's grid, rotation; parallel,
deterministic); then the datasets mixed by a fixed rows-per-step rule -> batch of global_batch //
process_count rows -> prefetch -> numpy: tokenized prompts and normalised actions. The batch carries
depth, not point maps (batch.py): the train step makes them.

The order is a pure function of (seed, step) (data/order.py): `make_train_iterator(start_step=N)`
yields exactly what an uninterrupted run yields from step N, reading at most one file's records and
one block's frames ahead of it, so resuming costs the same at any N. `data_state` names what the order
depends on, for the checkpoint; `check_data_state` explains a difference on resume.

`config.data.source = 'synthetic'` yields `synthetic.synthetic_batches` instead (no TensorFlow needed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os

import numpy as np

from geovla_jax.shared import transforms
from geovla_jax.data import normalization, order, tokenizer
from geovla_jax.shared.errors import DataOrderError  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)
STATS_FILE = "geovla_statistics.json"
INDEX_FILE = "geovla_index.json"


def _process(process_index, process_count):
    if process_index is None or process_count is None:
        import jax

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} is outside [0, process_count={process_count})")
    return process_index, process_count


@dataclasses.dataclass(frozen=True)
class Entry:
    """One `config.data.datasets` entry: name, normalised weight, and its feature map."""

    name: str
    weight: float
    layout: str
    features: object


def dataset_entries(config) -> list[Entry]:
    """The mixture: `data.datasets` entries (name, weight) or (name, weight, layout name in data.layouts)."""
    d = config.data
    entries = list(d.datasets)
    if not entries:
        raise ValueError("config.data.datasets is empty")
    out, seen = [], set()
    for e in entries:
        if not 2 <= len(e) <= 3:
            raise ValueError(f"config.data.datasets: entry {tuple(e)!r} must be (name, weight) or (name, weight, "
                             "layout)")
        name, layout = str(e[0]), str(e[2]) if len(e) == 3 else ""
        if name in seen:
            raise ValueError(f"config.data.datasets names {name!r} twice")
        seen.add(name)
        if layout and layout not in d.layouts:
            raise ValueError(f"config.data.datasets: dataset {name!r} asks for layout {layout!r}; config.data.layouts "
                             f"has {sorted(d.layouts.keys())}")
        out.append(Entry(name, float(e[1]), layout, d.layouts[layout] if layout else d.features))
    weights = np.asarray([e.weight for e in out])
    if (weights < 0).any() or weights.sum() <= 0:
        raise ValueError(f"config.data.datasets weights must be >= 0 with a positive sum, got {weights.tolist()}")
    return [dataclasses.replace(e, weight=float(w)) for e, w in zip(out, weights / weights.sum())]


def make_sources(config):
    from geovla_jax.data import rlds

    return [rlds.RLDSSource(e.name, config, i, e.features) for i, e in enumerate(dataset_entries(config))]


# ---------------------------------------------------------------- statistics and the dataset index

def _stats_key(features, config) -> dict:
    return {"action": features.action, "model_state": list(features.model_state),
            "gripper_close_is_max": bool(config.data.gripper_close_is_max)}


def user_cache_dir() -> str:
    """Per-user cache for statistics of datasets whose own directory is read-only."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "geovla_jax", "statistics")


def _cache_paths(source, config, suffix: str) -> list[str]:
    """Where a dataset's statistics ('.json') or index ('.index.json') may live, in lookup order."""
    from geovla_jax.data import tfds_dir

    tag = hashlib.sha1(source.dir.path.encode()).hexdigest()[:10]
    leaf = f"{os.path.basename(source.name.rstrip('/')).replace(':', '_')}_{tag}{suffix}"
    if config.data.stats_dir:
        return [tfds_dir.join(config.data.stats_dir, leaf)]
    beside = STATS_FILE if suffix == ".json" else INDEX_FILE
    return [tfds_dir.join(source.dir.path, beside), os.path.join(user_cache_dir(), leaf)]


def _read_cached(paths, source, fingerprint, key=None):
    """The first cached JSON for this fingerprint (and feature key); a stale one is logged and skipped."""
    from geovla_jax.data import tfds_dir

    stale = []
    for path in paths:
        if not tfds_dir.exists(path):
            continue
        try:
            value = json.loads(tfds_dir.read_text(path))
        except Exception as err:   # noqa: BLE001  (unreadable: a directory, a torn copy, no permission)
            log.warning("ignoring unreadable cache %s: %s", path, err)
            continue
        if value.get("fingerprint") != fingerprint:
            stale.append(f"{path} (fingerprint {value.get('fingerprint')}, now {fingerprint})")
        elif key is None or value.get("key") == key:     # else computed for another feature mapping
            return value
    if stale:    # only when no valid copy is found: a stale read-only copy beside the data is not news
        log.warning("dataset %r has changed since %s was written: recomputing its statistics and index",
                    source.name, ", ".join(stale))
    return None


def _write_cached(paths, value, what: str):
    from geovla_jax.data import tfds_dir

    for i, path in enumerate(paths):
        try:
            tfds_dir.write_text_atomic(path, json.dumps(value, indent=1))
            if i:
                log.info("%s cached at %s (%s is not writable)", what, path, paths[0])
            return path
        except Exception as err:   # noqa: BLE001  (OSError locally, tf.errors.OpError through gfile)
            log.warning("%s not cached at %s: %s", what, path, err)
    return None


def statistics_from_columns(actions, states, *, num_episodes: int, name: str, config, features=None) -> dict:
    """Statistics JSON of one dataset from all its actions [N, A] (and model states [N, S] or None)."""
    actions = np.asarray(actions)
    if not len(actions):
        raise ValueError(f"dataset {name!r}: no steps to compute statistics from")
    if not np.isfinite(actions).all():
        bad = np.argwhere(~np.isfinite(actions))[0]
        raise ValueError(f"dataset {name!r}: non-finite action at step {bad[0]}, dim {bad[1]}")
    features = config.data.features if features is None else features
    out = {"action": normalization.summarize(actions),
           "gripper": normalization.gripper_values(actions[:, -1], config.data.gripper_close_is_max),
           "num_frames": int(len(actions)), "num_episodes": int(num_episodes), "key": _stats_key(features, config)}
    if states is not None:
        states = np.asarray(states)
        if not np.isfinite(states).all():
            bad = np.argwhere(~np.isfinite(states))[0]
            raise ValueError(f"dataset {name!r}: non-finite model state at step {bad[0]}, dim {bad[1]}")
        out["state"] = normalization.summarize(states)
    return out


def scan_dataset(source, config) -> tuple[dict, dict]:
    """One pass over a dataset in canonical order -> (statistics, index).

    statistics: q01/q99/mean/std/min/max per action (and model state) dimension; index: the shard
    files and every episode's length per file, which data/order.py needs to place any frame.
    """
    from geovla_jax.data.tfds_dir import DatasetError

    roles = ["action"] + sorted(r for r in source.fields if r.startswith("model_state"))
    files = source.split.files
    lengths = [[] for _ in files]
    actions, states = [], []
    for f, cols in source.episode_columns(roles, config.data.num_parallel_calls):
        n = len(cols["action"])
        lengths[f].append(n)
        actions.append(cols["action"])
        if len(roles) > 1:
            states.append(np.concatenate([cols[r].reshape(n, -1) for r in roles[1:]], -1))
    for f, (have, want) in enumerate(zip(lengths, source.split.shard_lengths)):
        if len(have) != want:
            raise DatasetError(f"dataset {source.name!r}: {files[f]} holds {len(have)} episodes, its "
                               f"dataset_info.json says {want}")
    actions = np.concatenate(actions) if actions else np.zeros((0, config.model.action_dim), np.float32)
    stats = statistics_from_columns(actions, np.concatenate(states) if states else None,
                                    num_episodes=sum(map(len, lengths)), name=source.name, config=config,
                                    features=source.features)
    index = {"files": [f.rsplit("/", 1)[-1] for f in files], "episode_lengths": lengths}
    return stats, index


def _load(source, config) -> tuple[dict, dict]:
    """(statistics, index) of one dataset from its caches, recomputed in one pass where missing or stale."""
    fingerprint = source.dir.fingerprint(source.split.name)
    stats_paths, index_paths = _cache_paths(source, config, ".json"), _cache_paths(source, config, ".index.json")
    stats = _read_cached(stats_paths, source, fingerprint, _stats_key(source.features, config))
    index = _read_cached(index_paths, source, fingerprint)
    if stats is None or index is None:
        stats, index = scan_dataset(source, config)
        stats["fingerprint"] = index["fingerprint"] = fingerprint
        _write_cached(stats_paths, stats, f"statistics of {source.name!r}")
        _write_cached(index_paths, index, f"index of {source.name!r}")
    return stats, index


def load_or_compute_statistics(config, sources=None) -> dict:
    """{dataset_name: statistics} (JSON-serialisable), cached beside each dataset under its fingerprint.

    The cache goes to `data.stats_dir` if set, else beside the dataset, else (read-only dataset
    directory) to the per-user cache dir; a cache of another dataset version is recomputed with a
    warning. For `data.source = 'synthetic'`: statistics under which synthetic actions are already
    normalised.
    """
    if config.data.source == "synthetic":
        from geovla_jax.data import synthetic

        return synthetic.synthetic_statistics(config)
    sources = sources or make_sources(config)
    return {s.name: _load(s, config)[0] for s in sources}


# ---------------------------------------------------------------- the order

@dataclasses.dataclass
class Plan:
    """Everything the order of one process depends on, resolved: sources, statistics, orders."""

    sources: list
    stats: list
    indexes: list               # per dataset: {"files", "episode_lengths"} in canonical order
    entries: list
    weights: np.ndarray
    orders: list                # data/order.ShareOrder of this process per dataset
    shares: list                # per dataset: [(start, stop)] of every process
    fingerprints: list
    local_batch: int
    seed: int
    process_count: int


def make_plan(config, *, seed, process_index=0, process_count=1, shuffle=True, epochs=None, sources=None) -> Plan:
    from geovla_jax.data.tfds_dir import DatasetError

    global_batch = config.train.global_batch
    if global_batch % process_count:
        raise ValueError(f"train.global_batch={global_batch} is not divisible by process_count={process_count}")
    entries = dataset_entries(config)
    sources = sources or make_sources(config)
    loaded = [_load(s, config) for s in sources]
    orders, shares, fingerprints = [], [], []
    for entry, source, (stats, index) in zip(entries, sources, loaded):
        lengths = index["episode_lengths"]
        total = int(sum(map(sum, lengths)))
        cuts = order.shares(total, process_count)
        if cuts[process_index][1] <= cuts[process_index][0]:
            raise DatasetError(f"dataset {source.name!r}: {total} frames cannot be shared by {process_count} "
                               "processes")
        block = max(1, int(round(config.data.shuffle_buffer * entry.weight)))
        orders.append(order.ShareOrder(lengths, cuts[process_index], seed=seed, block=block, shuffle=shuffle,
                                       epochs=epochs, key=(order.stream_key(source.name), process_index)))
        shares.append(cuts)
        fingerprints.append(stats["fingerprint"])
    return Plan(sources, [s for s, _ in loaded], [i for _, i in loaded], entries,
                np.asarray([e.weight for e in entries]), orders, shares, fingerprints,
                global_batch // process_count, seed, process_count)


def data_state(config, *, seed=None, process_count=None, plan: Plan | None = None) -> dict:
    """JSON identity of the data order (saved in every checkpoint, compared on resume).

    Since the order is a pure function of (seed, step), this plus the train state's step is the data
    position. Holds the sampler version, seed, process count, batch and per dataset its
    seed-independent fingerprint, weight, frame count, block size and the processes' shares.
    """
    seed = config.seed if seed is None else seed
    if process_count is None:
        _, process_count = _process(None, None)
    base = {"source": config.data.source, "seed": int(seed), "process_count": int(process_count),
            "global_batch": int(config.train.global_batch)}
    if config.data.source == "synthetic":
        from geovla_jax.data import synthetic

        return dict(base, sampler=synthetic.SAMPLER)
    plan = plan or make_plan(config, seed=seed, process_count=process_count)
    return dict(base, sampler=order.SAMPLER, datasets=[
        {"name": e.name, "weight": e.weight, "fingerprint": fp, "frames": cuts[-1][1],
         "block": o.block, "shares": [list(c) for c in cuts]}
        for e, o, cuts, fp in zip(plan.entries, plan.orders, plan.shares, plan.fingerprints)])


def data_state_changes(saved: dict, current: dict) -> list[str]:
    """What differs between two data states, one sentence per difference (empty = same order)."""
    changes = []
    for key in sorted((set(saved) | set(current)) - {"datasets"}):
        if saved.get(key) != current.get(key):
            changes.append(f"{key}: {saved.get(key)!r} -> {current.get(key)!r}")
    old = {d["name"]: d for d in saved.get("datasets", [])}
    new = {d["name"]: d for d in current.get("datasets", [])}
    if list(old) != list(new) and set(old) == set(new):
        changes.append(f"dataset order: {list(old)} -> {list(new)}")
    for name in old.keys() - new.keys():
        changes.append(f"dataset {name!r} was removed")
    for name in new.keys() - old.keys():
        changes.append(f"dataset {name!r} was added")
    for name in old.keys() & new.keys():
        for key in sorted(set(old[name]) | set(new[name])):
            a, b = old[name].get(key), new[name].get(key)
            if a != b:
                what = "content changed (regenerated or another copy)" if key == "fingerprint" else f"{a!r} -> {b!r}"
                changes.append(f"dataset {name!r} {key}: {what}")
    return sorted(changes)


def check_data_state(saved: dict | None, current: dict, *, allow_change: bool = False) -> list[str]:
    """Raise DataOrderError if a checkpoint's data order differs from the current one (unless allowed:
    then log a warning). Returns the differences. `saved` None (an older checkpoint) passes."""
    if saved is None:
        return []
    changes = data_state_changes(saved, current)
    if changes and not allow_change:
        raise DataOrderError("the checkpoint was trained on another data order, so resuming would not continue "
                             "its data stream: " + "; ".join(changes) + ". Set config.data.allow_order_change="
                             "True to resume with the new order anyway.")
    if changes:
        log.warning("resuming with a changed data order (data.allow_order_change): %s", "; ".join(changes))
    return changes


# ---------------------------------------------------------------- batches

def _tf_dataset(config, plan: Plan, *, start_step: int, stop_step: int | None, read_counters=None):
    """tf.data batches of steps [start_step, stop_step) (None: until the finite epochs end). Every table
    the reader follows (segments, block permutations, rows per step) is computed here in numpy: no
    Python runs inside tf.data. read_counters: see Batches."""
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
        ds = source.stream(plan.orders[i], int(start[i]), stop, parallel=parallel,
                           counter=(read_counters or {}).get(source.name))
        streams.append(ds.map(source.decode_frame, deterministic=True,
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
    return out


def make_tokenizer(config):
    return tokenizer.make_tokenizer(config.model.vlm, prompt_template=config.data.prompt_template)


WINDOW_ROWS = 1 << 16      # rows per process whose read plan is laid out at once (tables of ~that many ints)


class Batches:
    """Iterator of this process's numpy batches of steps start_step, start_step + 1, ...

    The endless stream is served in windows of WINDOW_ROWS rows: each window is a tf.data pipeline
    built from numpy tables, started exactly where the previous one ended (the order being a pure
    function of the step, a window boundary is an ordinary O(1) resume).

    read_counters: a test's hook to measure resume cost, {dataset name: tf.Variable int64 [3]} that the
    reader adds to as it pulls (rlds.RLDSSource.stream); None, as in training, puts no op in the reader.
    """

    def __init__(self, config, plan: Plan, *, start_step: int, epochs, with_frame_ids: bool,
                 window_rows: int = WINDOW_ROWS, tokenizer=None, read_counters=None):
        self.config, self.plan, self._with_ids, self._counters = config, plan, with_frame_ids, read_counters
        self._tok = tokenizer or make_tokenizer(config)
        self._window = None if epochs is not None else max(1, window_rows // plan.local_batch)
        self._open(start_step)

    def _open(self, step: int):
        stop = None if self._window is None else step + self._window
        self._dataset = _tf_dataset(self.config, self.plan, start_step=step, stop_step=stop,
                                    read_counters=self._counters)
        self._batches, self._step, self._stop = self._dataset.as_numpy_iterator(), step, stop

    def __iter__(self):
        return self

    def __next__(self):
        if self._step == self._stop:
            self._open(self._stop)
        raw = next(self._batches)
        self._step += 1
        return _finish(raw, self.config, self.plan.stats, self._tok, self._with_ids)


def make_train_iterator(config, *, seed, start_step=0, process_index=None, process_count=None, epochs=None,
                        shuffle=True, with_frame_ids=False, tokenizer=None) -> Batches:
    """Iterator of numpy batches: this process's global_batch // process_count rows of global steps
    start_step, start_step + 1, ...; the batch of step s is the same whatever step the iterator started at.

    epochs=None repeats forever (training); epochs=k with shuffle=False reads each frame of this process's
    share k times in file order, keeping the last partial batch (evaluation; start_step must be 0).
    with_frame_ids adds `frame_id` ("<shard file>__<record>:<step>") and `dataset_index` rows, for tests
    and debugging (strings: not for devices). tokenizer: the prompt tokenizer (default: the config's; a
    resumed run passes the one stored in its checkpoint).
    """
    process_index, process_count = _process(process_index, process_count)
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
                   tokenizer=tokenizer)

"""The order plan: what one process's data order depends on, resolved, and that order's identity.

data/order.py defines the order in numpy from numbers alone (episode lengths, a share, a seed); this
module supplies those numbers from the config and the datasets (the mixture, each dataset's cached
index and fingerprint), and names the result for checkpoints: `data_state` is saved with every step,
`check_data_state` explains a difference on resume. Kept beside order.py, not in it, so the definition
stays pure (no config, no files, no TensorFlow) and the tests can check the stream against it alone.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from geovla_jax.data import dataset_statistics, mixture, order
from geovla_jax.shared.errors import DataOrderError  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)


def resolve_process(process_index, process_count) -> tuple[int, int]:
    """(process_index, process_count), each None taken from jax; checked to name a real process."""
    if process_index is None or process_count is None:
        import jax

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} is outside [0, process_count={process_count})")
    return process_index, process_count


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
    """The plan of process `process_index`: each dataset's share, block size and ShareOrder (reads or
    writes the statistics and index caches: a dataset's index is what places its frames)."""
    from geovla_jax.data.tfds_dir import DatasetError

    global_batch = config.train.global_batch
    if global_batch % process_count:
        raise ValueError(f"train.global_batch={global_batch} is not divisible by process_count={process_count}")
    entries = mixture.dataset_entries(config)
    sources = sources or mixture.make_sources(config)
    loaded = [dataset_statistics.load_statistics_and_index(s, config) for s in sources]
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
        _, process_count = resolve_process(None, None)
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
    for key in sorted((set(saved) | set(current)) - {"datasets", "skipped"}):   # skipped: a record, not the order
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

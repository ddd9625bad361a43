"""Corrupt data met mid-training: which record or frame is at fault, and what a run skips.

Why here and not in tf.data: an error inside the pipeline (a TFRecord whose CRC fails, a shard cut short
or deleted, an episode whose arrays disagree in length, an image that does not decode) stops the whole
iterator and names neither the shard nor the record. So when reading the batch of step s fails, the
records that batch could have come from (the shuffle blocks of its draws) are read again one at a time
here, eagerly, to find the ones at fault, then its frames are decoded one at a time.

`config.data.bad_records` decides what happens next:
  fail (default)  stop with a DatasetError naming the dataset, shard, record (and step for a frame);
                  the loop saves a checkpoint at the last good step first.
  skip            train on: every row that would have come from a faulty record (or an undecodable frame)
                  is replaced by a placeholder row with `action_mask` all False, so it adds nothing to
                  the loss, and counted (metrics.jsonl: data/skipped_records, data/skipped_frames,
                  data/skipped_rows; a warning per fault in the log). Rows are replaced, never dropped,
                  so the data order stays a pure function of (seed, step) and a resumed run draws what an
                  uninterrupted one draws; the checkpoint records the list, so the counts carry over.
"""

from __future__ import annotations

import dataclasses
import logging
import re

import numpy as np

from geovla_jax.data import order
from geovla_jax.shared.errors import ConfigError, DatasetError

log = logging.getLogger(__name__)
POLICIES = ("fail", "skip")


def policy(config) -> str:
    value = config.data.get("bad_records", "fail")
    if value not in POLICIES:
        raise ConfigError(f"config.data.bad_records={value!r}: expected one of {POLICIES}")
    return value


@dataclasses.dataclass(frozen=True)
class Fault:
    """One unreadable record (step None) or undecodable frame of a dataset."""

    dataset: str
    shard: str               # the shard file's name
    record: int              # the episode's index inside its shard file
    step: int | None
    reason: str

    def describe(self) -> str:
        where = f"dataset {self.dataset!r}: shard {self.shard}, record {self.record}"
        return where + (f", step {self.step}" if self.step is not None else "") + f": {self.reason}"


def _message(err) -> str:
    """A TF error's message without its op-name prefix."""
    text = getattr(err, "message", None) or str(err)
    text = re.sub(r"\{\{[^}]*\}\}\s*", "", text).strip()
    text = re.sub(r"\s*\[Op:\w+\]( name:.*)?$", "", (text.splitlines() or [""])[0])
    return text[:300] or type(err).__name__


class Skips:
    """What a run skips, per dataset: records {(file index, record): reason}, frames {frame_id: reason};
    and the placeholder each dataset's skipped rows are made from (its first readable record)."""

    def __init__(self):
        self.records: dict = {}
        self.frames: dict = {}
        self._templates: dict = {}

    def add(self, source, fault: Fault) -> None:
        if fault.step is None:
            file = [f.rsplit("/", 1)[-1] for f in source.split.files].index(fault.shard)
            self.records.setdefault(source.name, {})[(file, fault.record)] = fault.reason
        else:
            self.frames.setdefault(source.name, {})[f"{fault.shard}__{fault.record}:{fault.step}"] = fault.reason

    def of(self, source):
        """(records {(file, record)}, frame ids [str], template) of one dataset, or None if it skips nothing."""
        records, frames = self.records.get(source.name, {}), self.frames.get(source.name, {})
        if not records and not frames:
            return None
        if source.name not in self._templates:
            self._templates[source.name] = template(source, records)
        return set(records), sorted(frames), self._templates[source.name]

    def counts(self) -> dict:
        return {"data/skipped_records": float(sum(map(len, self.records.values()))),
                "data/skipped_frames": float(sum(map(len, self.frames.values())))}

    def to_json(self, sources) -> dict:
        names = {s.name: s for s in sources}
        return {"records": {d: [[names[d].split.files[f].rsplit("/", 1)[-1], r, why] for (f, r), why in sorted(v.items())]
                            for d, v in self.records.items()},
                "frames": {d: sorted([k, why] for k, why in v.items()) for d, v in self.frames.items()}}

    @classmethod
    def from_json(cls, value: dict | None, sources) -> "Skips":
        out = cls()
        names = {s.name: s for s in sources}
        for d, rows in (value or {}).get("records", {}).items():
            if d in names:
                for shard, record, why in rows:
                    out.add(names[d], Fault(d, shard, int(record), None, why))
        for d, rows in (value or {}).get("frames", {}).items():
            if d in names:
                out.frames.setdefault(d, {}).update({k: why for k, why in rows})
        return out


def template(source, skipped=()) -> dict:
    """The placeholder of a dataset's skipped rows: its first record that reads and parses, and the raw
    (undecoded) image and depth of that episode's first frame."""
    import tensorflow as tf

    for f, count in enumerate(source.split.shard_lengths):
        for r in range(count):
            if (f, r) in skipped or check_record(source, f, r) is not None:
                continue
            raw = _read(source, f, r)
            frame = source.episode_frames(raw, f, r, 0, 1)
            return {"record": raw, "image": frame["image"][0], "depth": frame.get("depth", tf.zeros([1]))[0]}
    raise DatasetError(f"dataset {source.name!r}: no record is readable, nothing to train on")


def _read(source, file: int, record: int):
    import tensorflow as tf

    pulled = list(tf.data.TFRecordDataset(source.split.files[file]).skip(record).take(1))
    if not pulled:
        raise DatasetError(f"the shard ends before record {record}")
    return pulled[0]


def check_record(source, file: int, record: int) -> str | None:
    """Why record `record` of shard `file` cannot be read, parsed and cut into frames (None: it can)."""
    import tensorflow as tf

    try:
        source.episode_frames(_read(source, file, record), file, record, 0, -1)
    except (tf.errors.OpError, DatasetError, ValueError) as err:
        return _message(err)
    return None


def check_frames(source, file: int, record: int, steps) -> dict:
    """{step: why it does not decode} of the frames `steps` of a readable record (the record read once)."""
    import tensorflow as tf

    frames = source.episode_frames(_read(source, file, record), file, record, 0, -1)
    out = {}
    for t in steps:
        try:
            source.decode_frame({k: v[t] for k, v in frames.items()})
        except (tf.errors.OpError, ValueError) as err:
            out[t] = _message(err)
    return out


def find_faults(plan, step: int, skips: Skips) -> list[Fault]:
    """The faults behind a failed read of step `step`: first the unreadable records of the shuffle blocks
    its draws come from, else its undecodable frames (each checked alone; those already skipped left out)."""
    lo = order.consumed(step, plan.weights, plan.local_batch)
    hi = order.consumed(step + 1, plan.weights, plan.local_batch)
    faults = []
    for i, source in enumerate(plan.sources):
        if hi[i] <= lo[i]:
            continue
        share, known = plan.orders[i], skips.records.get(source.name, {})
        first, last = share.block_start(int(lo[i])), share.block_start(int(hi[i]) - 1) + share.block
        records = sorted({share.frame(n)[:2] for n in range(first, last)} - set(known))
        for f, r in records:
            why = check_record(source, f, r)
            if why is not None:
                faults.append(Fault(source.name, _shard(source, f), r, None, why))
    if faults:
        return faults
    for i, source in enumerate(plan.sources):
        share = plan.orders[i]
        known, records = skips.frames.get(source.name, {}), skips.records.get(source.name, {})
        wanted = {}
        for n in range(int(lo[i]), int(hi[i])):
            f, r, t = share.frame(n)
            if (f, r) not in records and f"{_shard(source, f)}__{r}:{t}" not in known:
                wanted.setdefault((f, r), set()).add(t)
        for (f, r), steps in sorted(wanted.items()):
            for t, why in sorted(check_frames(source, f, r, steps).items()):
                faults.append(Fault(source.name, _shard(source, f), r, t, why))
    return faults


def missing_shard_faults(source) -> list[Fault]:
    """Every record of the shards of `source` that do not exist (a skip run starts without them)."""
    return [Fault(source.name, _shard(source, f), r, None, "the shard file is missing")
            for f in source.missing_files for r in range(source.split.shard_lengths[f])]


def _shard(source, file: int) -> str:
    return source.split.files[file].rsplit("/", 1)[-1]


def placeholder_rows(segments: np.ndarray, records: set, lengths) -> np.ndarray:
    """The read plan's segments [n, 5] (file, record, count, first step, stop) as rows [m, 7] (+ skipped,
    frames): each skipped record becomes a row of its own, whose frames the reader makes from the
    placeholder instead of reading it; `lengths[f][r]` = episode lengths (the dataset's index)."""
    rows = []
    bad_files = {f for f, _ in records}
    for file, record, count, lo, hi in segments.tolist():
        if file not in bad_files or not any((file, r) in records for r in range(record, record + count)):
            rows.append((file, record, count, lo, hi, 0, 0))
            continue
        run = None
        for r in range(record, record + count):
            first, stop = (lo if r == record else 0), (hi if r == record + count - 1 else -1)
            if (file, r) in records:
                if run:
                    rows.append(run)
                    run = None
                end = int(lengths[file][r]) if stop < 0 else min(stop, int(lengths[file][r]))
                rows.append((file, r, 1, first, stop, 1, max(end - first, 0)))
            elif run is None:
                run = [file, r, 1, first, stop, 0, 0]
            else:
                run[2] += 1
                run[4] = stop
        if run:
            rows.append(tuple(run))
    return np.asarray(rows, np.int64).reshape(-1, 7)

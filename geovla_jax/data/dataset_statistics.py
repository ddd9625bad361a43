"""Per-dataset statistics and index: one pass over a dataset, cached as JSON under its fingerprint.

statistics: action (and model state) quantiles the normalisation needs; index: the shard files and
every episode's length per file, which data/order.py needs to place any frame. Both come from the same
scan, so they are cached and invalidated together: a dataset regenerated in place (another
fingerprint) is rescanned with a warning. File names and JSON keys are what existing caches hold.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os

import numpy as np

from geovla_jax.data import bad_records, mixture, normalization

log = logging.getLogger(__name__)
STATS_FILE = "geovla_statistics.json"
INDEX_FILE = "geovla_index.json"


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
    try:
        for f, cols in source.episode_columns(roles, config.data.num_parallel_calls):
            n = len(cols["action"])
            lengths[f].append(n)
            actions.append(cols["action"])
            if len(roles) > 1:
                states.append(np.concatenate([cols[r].reshape(n, -1) for r in roles[1:]], -1))
    except Exception as err:    # noqa: BLE001 - tf.errors.OpError: a corrupt, cut or missing shard
        f = _failing_file(lengths, source.split.shard_lengths)
        raise DatasetError(f"dataset {source.name!r}: the statistics pass could not read shard {files[f]} at its "
                           f"record {len(lengths[f])}: {bad_records._message(err)}. The pass reads every "
                           "record, whatever config.data.bad_records says: repair or remove the shard") from err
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


def _failing_file(lengths, expected) -> int:
    """The file a scan that read `lengths` (episodes per file, files in order) failed in: the first one
    holding fewer episodes than its dataset_info.json says."""
    return next((f for f, (have, want) in enumerate(zip(lengths, expected)) if len(have) < want), len(lengths) - 1)


def load_statistics_and_index(source, config) -> tuple[dict, dict]:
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
    sources = sources or mixture.make_sources(config)
    return {s.name: load_statistics_and_index(s, config)[0] for s in sources}

"""A prepared TFDS dataset directory, read through tf.io.gfile (local paths, gs://, or any filesystem TF has).

Why not `tfds.builder`: TFDS resolves paths with etils.epath, which knows local paths and a few cloud
schemes only, and its reader decides the file order itself. The trainer needs the split's files in
their canonical order (the data order is a function of them, data/order.py) and must read any path
TensorFlow reads, so this module takes the two JSON files TFDS writes (`dataset_info.json`,
`features.json`) and the shard files, and nothing else, all through `tf.io.gfile`.

A dataset is named `name`, `name:1.2.0` (a version under `data_dir/name/`; default: the highest), or a
directory path holding `dataset_info.json`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import re

from geovla_jax.shared.errors import DatasetError  # noqa: F401  (re-exported)

_VERSION = re.compile(r"^\d+\.\d+\.\d+$")
INFO, FEATURES = "dataset_info.json", "features.json"


def join(*parts: str) -> str:
    """Path join that keeps URL schemes (`gs://b` + `x` -> `gs://b/x`)."""
    head, *rest = [str(p) for p in parts if str(p)]
    for part in rest:
        head = head.rstrip("/") + "/" + part.strip("/")
    return head


def isdir(path: str) -> bool:
    import tensorflow as tf

    return bool(path) and tf.io.gfile.isdir(path)


def exists(path: str) -> bool:
    import tensorflow as tf

    return bool(path) and tf.io.gfile.exists(path)


def read_text(path: str) -> str:
    import tensorflow as tf

    with tf.io.gfile.GFile(path, "r") as f:
        return f.read()


def write_text_atomic(path: str, text: str) -> None:
    """`text` into `path` (local or remote) through tf.io.gfile, via a temporary name and a rename."""
    import tensorflow as tf

    from geovla_jax.shared import files

    class GFileFs:
        makedirs = staticmethod(tf.io.gfile.makedirs)
        exists = staticmethod(tf.io.gfile.exists)
        remove = staticmethod(tf.io.gfile.remove)
        rename = staticmethod(lambda src, dst: tf.io.gfile.rename(src, dst, overwrite=True))

    files.write_text(path, text, fs=GFileFs, open_fn=tf.io.gfile.GFile)


def _listing(path: str):
    import tensorflow as tf

    return sorted(p.rstrip("/") for p in tf.io.gfile.listdir(path)) if isdir(path) else "no such directory"


def _version_key(v: str):
    return tuple(int(x) for x in v.split("."))


def resolve(name: str, data_dir: str) -> str:
    """The version directory (holding dataset_info.json) of dataset `name`."""
    if exists(join(name, INFO)):
        return name
    base, _, version = name.partition(":")
    if isdir(base) and not data_dir:
        data_dir, base = base, ""
    elif not data_dir:
        raise DatasetError(f"dataset {name!r}: config.data.data_dir is empty and {name!r} is not a directory")
    root = join(data_dir, base) if base else data_dir
    if not isdir(root):
        raise DatasetError(f"dataset {name!r} not found in data_dir {data_dir!r} (it has: {_listing(data_dir)})")
    if version:
        if not exists(join(root, version, INFO)):
            raise DatasetError(f"dataset {name!r}: no version {version} under {root!r} (it has: {_listing(root)})")
        return join(root, version)
    import tensorflow as tf

    versions = [v.rstrip("/") for v in tf.io.gfile.listdir(root)]
    versions = sorted((v for v in versions if _VERSION.match(v) and exists(join(root, v, INFO))), key=_version_key)
    if not versions:
        raise DatasetError(f"dataset {name!r}: {root!r} holds no prepared version (a x.y.z directory with "
                           f"{INFO}; it has: {_listing(root)})")
    return join(root, versions[-1])


def _shard_name(template: str, dataset: str, split: str, file_format: str, index: int, count: int) -> str:
    """TFDS's shard file name for one shard (the placeholders of its ShardedFileTemplate)."""
    return (template.replace("{DATASET}", dataset).replace("{SPLIT}", split).replace("{FILEFORMAT}", file_format)
            .replace("{SHARD_X_OF_Y}", f"{index:05d}-of-{count:05d}").replace("{SHARD_INDEX}", f"{index:05d}")
            .replace("{NUM_SHARDS}", f"{count:05d}"))


@dataclasses.dataclass(frozen=True)
class Split:
    """One split's shard files in canonical (TFDS) order and the episodes each holds."""

    name: str
    files: tuple            # full paths
    shard_lengths: tuple    # episodes per file
    num_bytes: int

    @property
    def num_episodes(self) -> int:
        return sum(self.shard_lengths)


class DatasetDir:
    """The metadata of one prepared TFDS dataset: features, splits and a content fingerprint."""

    def __init__(self, name: str, data_dir: str):
        import tensorflow_datasets as tfds

        self.name = name
        self.path = resolve(name, data_dir)
        self._info_text = read_text(join(self.path, INFO))
        self.info = json.loads(self._info_text)
        features_path = join(self.path, FEATURES)
        if not exists(features_path):
            raise DatasetError(f"dataset {name!r}: {features_path} is missing (TFDS >= 4.0 writes it beside "
                               f"{INFO})")
        self._features_text = read_text(features_path)
        self.features = tfds.features.FeatureConnector.from_json(json.loads(self._features_text))
        self.version = str(self.info.get("version", ""))
        self.file_format = str(self.info.get("fileFormat", "tfrecord"))
        if self.file_format != "tfrecord":
            raise DatasetError(f"dataset {name!r} is stored as {self.file_format}; the loader reads tfrecord")
        self.splits = {}
        dataset = self.info.get("name", "")
        for s in self.info.get("splits", []):
            lengths = tuple(int(n) for n in s.get("shardLengths", []))
            template = s.get("filepathTemplate") or "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
            files = tuple(join(self.path, _shard_name(template, dataset, s["name"], self.file_format, i, len(lengths)))
                          for i in range(len(lengths)))
            self.splits[s["name"]] = Split(s["name"], files, lengths, int(s.get("numBytes", 0)))

    def split(self, split: str, allow_missing: bool = False) -> Split:
        """One split; its shard files must all exist unless `allow_missing` (data.bad_records='skip':
        then the missing ones are logged and their records skipped)."""
        if split not in self.splits:
            raise DatasetError(f"dataset {self.name!r} has no split {split!r}; it has {sorted(self.splits)}")
        s = self.splits[split]
        if s.num_episodes == 0:
            raise DatasetError(f"dataset {self.name!r} split {split!r} has no episodes")
        missing = [f for f in s.files if not exists(f)]
        if missing and allow_missing:
            logging.getLogger(__name__).warning(
                "dataset %r: split %r lists %d shard files that do not exist (e.g. %s): their episodes are "
                "skipped (config.data.bad_records='skip')", self.name, split, len(missing), missing[0])
        elif missing:
            raise DatasetError(f"dataset {self.name!r}: split {split!r} lists {len(missing)} shard files that do not "
                               f"exist, e.g. {missing[0]} (the directory has: {_listing(self.path)})")
        return s

    def fingerprint(self, split: str) -> str:
        """Seed- and location-independent identity of a split's content.

        dataset_info.json records the version, every shard's episode count and the split's byte count,
        all of which a regeneration rewrites; features.json fixes how the bytes parse. The shard
        names fix the canonical file order. Stat-ing every shard would add one remote call per file.
        """
        s = self.splits[split]
        h = hashlib.sha256()
        for part in (self._info_text, self._features_text, split, *[f.rsplit("/", 1)[-1] for f in s.files]):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()[:20]

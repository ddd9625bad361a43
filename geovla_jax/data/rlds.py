"""One RLDS dataset -> tf.data streams of frames (trajectory transforms, then frame decoding).

Feature roles map to RLDS paths through a feature map (`config.data.features`, or the dataset's layout
in `config.data.layouts`, see configs/libero.py): a path under `steps/` is per step, any other path
(e.g. `episode_metadata/camera_intrinsics`) is per episode and is broadcast to every step;
`path[a:b]` takes a slice of the last axis; "" = the dataset has no such feature. Depth, cameras and
the end-effector pose are read only where a point map is made (`model.use_point_branch` and a depth
path): an RGB-only dataset gives rows with `has_points` False, which train in `vl_only` mode.

Episodes are read with the steps undecoded, so encoded fields (JPEG/PNG images, zlib depth) stay as
bytes through the block shuffle and are decoded per frame afterwards (`decode_frame`), the octo
recipe: chunk and pad per trajectory, decode per frame. Which records are read, in which order, is
decided by data/order.py; `stream` only follows its plan.
"""

from __future__ import annotations

import dataclasses
import functools
import re

import numpy as np

from geovla_jax.shared import transforms
from geovla_jax.data import bad_records, tfds_dir
from geovla_jax.data.tfds_dir import DatasetError

ROLES = ("image", "depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot", "action", "instruction")
POINT_ROLES = ("depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot")   # read only for point maps
DEFERRED = ("image", "depth")          # decoded after the shuffle
_PATH = re.compile(r"^(?P<path>[^\[\]]+?)(\[(?P<start>-?\d*):(?P<stop>-?\d*)\])?$")
_READ_BUFFER = 8 << 20                 # bytes per TFRecord read (remote filesystems want large reads)

__all__ = ["DatasetError", "RLDSSource", "parse_path", "leaf_paths", "POINT_ROLES", "ROLES"]


@dataclasses.dataclass(frozen=True)
class Field:
    """Where one role lives: path parts, optional last-axis slice, per step or per episode."""

    role: str
    parts: tuple
    start: int | None
    stop: int | None
    feature: object          # the tfds FeatureConnector
    per_step: bool
    encoded: bool            # raw value is bytes that need feature.decode_example


def parse_path(spec: str):
    m = _PATH.match(spec.strip())
    if not m:
        raise DatasetError(f"data.features: cannot parse feature path {spec!r} (want 'a/b/c' or 'a/b/c[0:3]')")
    to_int = lambda s: int(s) if s not in (None, "") else None  # noqa: E731
    return tuple(m["path"].strip("/").split("/")), to_int(m["start"]), to_int(m["stop"])


def leaf_paths(features, prefix: str = "") -> list[str]:
    """Every leaf feature path of a tfds FeaturesDict (for error messages)."""
    import tensorflow_datasets as tfds

    if isinstance(features, tfds.features.Dataset):
        features = features.feature
    if isinstance(features, tfds.features.FeaturesDict):
        return [p for k in sorted(features.keys()) for p in leaf_paths(features[k], f"{prefix}{k}/")]
    return [prefix.rstrip("/")]


def _lookup(features, parts):
    import tensorflow_datasets as tfds

    node = features
    for part in parts:
        if isinstance(node, tfds.features.Dataset):
            node = node.feature
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node.keys():
            return None
        node = node[part]
    return node


def needs_points(config, features) -> bool:
    """Whether rows of a dataset with this feature map carry a point map."""
    return bool(config.model.use_point_branch and features.depth)


class RLDSSource:
    """One dataset: its directory, resolved fields, and tf.data transforms from records to frames."""

    def __init__(self, name: str, config, index: int = 0, features=None):
        self.name, self.config, self.index = name, config, index
        self.features = config.data.features if features is None else features
        self._raw_inputs = None
        d, f = config.data, self.features
        self.dir = tfds_dir.DatasetDir(name, d.data_dir)
        skip = bad_records.policy(config) == "skip"
        self.split = self.dir.split(d.split, allow_missing=skip)
        self.missing_files = [f for f, path in enumerate(self.split.files) if skip and not tfds_dir.exists(path)]
        self.has_points = needs_points(config, f)
        roles = ["image", "action", "instruction"] + (list(POINT_ROLES) if self.has_points else [])
        specs = {role: f[role] for role in roles}
        specs.update({f"model_state{i}": p for i, p in enumerate(f.model_state)})
        feats = self.dir.features
        raw_spec = self._records(0).map(self.parse).element_spec
        self.fields = {}
        for role, spec in specs.items():
            if not spec:
                raise DatasetError(f"dataset {name!r}: feature role {role!r} has no path (data.features.{role} "
                                   "is empty) but the model needs it")
            parts, start, stop = parse_path(spec)
            feature = _lookup(feats, parts)
            if feature is None:
                hint = (f"; if {name!r} has no depth, give it a layout with depth='' (config.data.layouts; its "
                        "rows then train in vl_only mode) or train the 2D baseline (model.use_point_branch="
                        "False)" if role in POINT_ROLES else "")
                raise DatasetError(f"dataset {name!r} has no feature {'/'.join(parts)!r} (role {role!r}){hint}; "
                                   f"it has: {', '.join(leaf_paths(feats))}")
            raw = raw_spec
            for part in parts:
                raw = raw[part]
            encoded = raw.dtype.name == "string" and np.dtype(feature.np_dtype).kind not in "OSU"
            self.fields[role] = Field(role, parts, start, stop, feature, parts[0] == "steps", encoded)
        if not self.fields["action"].per_step:
            raise DatasetError(f"dataset {name!r}: the action feature must be per step (under steps/)")
        self.check_shapes()

    # ---- validation ----
    def _shape(self, role):
        f = self.fields[role]
        shape = tuple(f.feature.shape)
        if f.start is not None or f.stop is not None:
            if not shape or shape[-1] is None:
                raise DatasetError(f"dataset {self.name!r}: {'/'.join(f.parts)} {shape} cannot be sliced")
            shape = shape[:-1] + (len(range(shape[-1])[slice(f.start, f.stop)]),)
        return shape

    def depth_shape(self) -> tuple:
        """[H, W] of the depth image (point datasets only)."""
        return self._shape("depth")[:2]

    def check_shapes(self):
        m = self.config.model
        want = {"intrinsics": (3, 3), "extrinsics": (4, 4), "ee_pos": (3,), "ee_rot": (3,),
                "action": (m.action_dim,), "instruction": ()}
        for role, shape in want.items():
            if role in self.fields and self._shape(role) != shape:
                raise DatasetError(f"dataset {self.name!r}: feature {'/'.join(self.fields[role].parts)} "
                                   f"(role {role!r}) has shape {self._shape(role)}, expected {shape}")
        image = self._shape("image")
        if len(image) != 3 or image[-1] != 3 or None in image:
            raise DatasetError(f"dataset {self.name!r}: image feature has shape {image}, expected [H, W, 3] of a "
                               "fixed size (the resize taps are computed once per size)")
        if self.has_points:
            depth = self._shape("depth")
            if not (len(depth) == 2 or (len(depth) == 3 and depth[-1] == 1)) or None in depth:
                raise DatasetError(f"dataset {self.name!r}: depth feature has shape {depth}, expected [H, W] of a "
                                   "fixed size")
        state = sum(int(np.prod(self._shape(r))) for r in self.fields if r.startswith("model_state"))
        if state != m.state_dim:
            raise DatasetError(f"dataset {self.name!r}: data.features.model_state gives {state} dims, "
                               f"model.state_dim is {m.state_dim}")

    # ---- reading ----
    def parse(self, record):
        """Serialized episode -> nested dict; steps stay undecoded ([T] bytes for images, depth)."""
        import tensorflow_datasets as tfds

        return self.dir.features.deserialize_example(record, decoders={"steps": tfds.decode.SkipDecoding()})

    def _records(self, file):
        import tensorflow as tf

        return tf.data.TFRecordDataset(tf.constant(self.split.files)[file], buffer_size=_READ_BUFFER)

    def _get(self, episode, role, length):
        import tensorflow as tf

        f = self.fields[role]
        value = episode
        for part in f.parts:
            value = value[part]
        if f.encoded and role not in DEFERRED:
            value = (f.feature.decode_batch_example(value) if f.per_step else f.feature.decode_example(value))
        if f.start is not None or f.stop is not None:
            value = value[..., f.start:f.stop]
        if not f.per_step:
            value = tf.repeat(value[None], length, axis=0)
        return value

    def _episode_frames(self, record, file, index, lo, hi, skipped=False, count=0):
        """One serialized episode -> its frames [lo, hi) (hi < 0: to the end), with T-step action chunks
        computed over the whole episode (past the end: last action repeated, masked).

        skipped: `record` is the placeholder of a skipped record (data/bad_records.py); its first frame is
        repeated `count` times, masked out (`action_mask` False) and marked `skipped`. Every per-step field
        must have the action's number of steps, else the read fails naming the field.
        """
        import tensorflow as tf
        import tensorflow.experimental.numpy as tnp

        lo, hi = tf.where(skipped, tf.constant(0, tf.int64), lo), tf.where(skipped, tf.constant(1, tf.int64), hi)
        episode = self.parse(record)
        chunk = self.config.model.chunk
        action = tf.cast(self._get(episode, "action", None), tf.float32)
        length = tf.shape(action, out_type=tf.int64)[0]
        hi = tf.where(hi < 0, length, tf.minimum(hi, length))
        lo = tf.minimum(lo, hi)
        steps = tf.range(lo, hi)
        chunk_index, chunk_mask = transforms.action_chunk(steps, length, chunk, xp=tnp)
        name = tf.strings.regex_replace(tf.constant(self.split.files)[file], r"^.*/", "")
        frames = {
            "actions": tf.gather(action, chunk_index),
            "action_mask": chunk_mask,
            "dataset_index": tf.fill(tf.shape(steps), self.index),
            "frame_id": tf.strings.join([name, "__", tf.strings.as_string(index), ":", tf.strings.as_string(steps)]),
        }
        checks = []
        for role in self.fields:
            if role == "action" or role.startswith("model_state"):
                continue
            value = self._get(episode, role, length)
            if self.fields[role].per_step:
                checks.append(self._same_length(value, role, length))
            frames[role] = value[lo:hi]
        states = []
        for r in sorted(self.fields):
            if r.startswith("model_state"):
                value = self._get(episode, r, length)
                checks.append(self._same_length(value, r, length))
                states.append(tf.cast(value[lo:hi], tf.float32))
        if states:
            frames["state"] = tf.concat([tf.reshape(s, [hi - lo, -1]) for s in states], axis=-1)
        with tf.control_dependencies(checks):
            frames = {k: tf.identity(v) for k, v in frames.items()}
        repeats = tf.where(skipped, tf.cast(count, tf.int64), tf.constant(1, tf.int64))
        frames = {k: tf.repeat(v, repeats, axis=0) for k, v in frames.items()}
        n = tf.shape(frames["actions"])[0]
        frames["skipped"] = tf.fill([n], tf.cast(skipped, tf.bool))
        frames["frame_id"] = tf.where(frames["skipped"], tf.strings.join([name, "__", tf.strings.as_string(index),
                                                                          ":skipped"]), frames["frame_id"])
        frames["action_mask"] = tf.logical_and(frames["action_mask"], tf.logical_not(frames["skipped"])[:, None])
        return frames

    def _same_length(self, value, role, length):
        import tensorflow as tf

        path = "/".join(self.fields[role].parts)
        return tf.debugging.assert_equal(tf.shape(value, out_type=tf.int64)[0], length, message=(
            f"the episode's {path} (role {role!r}) does not have one entry per step of its action"))

    def episode_frames(self, record, file: int, index: int, lo: int, hi: int) -> dict:
        """`_episode_frames` of one record, outside tf.data (data/bad_records.py checks records with it)."""
        import tensorflow as tf

        return self._episode_frames(record, tf.constant(file, tf.int64), tf.constant(index, tf.int64),
                                    tf.constant(lo, tf.int64), tf.constant(hi, tf.int64))

    def stream(self, order, start: int, stop: int | None = None, *, parallel=-1, counter=None, skips=None,
               lengths=None):
        """Undecoded frames of `order` (data/order.ShareOrder) for its draws [start, stop).

        Follows the order's read plan: from the start of the block holding draw `start` (records
        skipped inside one file only), whole blocks, each permuted, then the draws before `start`
        dropped. counter: None, or a tf.Variable int64 [3] (a test's, to measure resume cost) that gets
        [segments, records skipped unparsed, records parsed] added as the reader pulls them
        (read-ahead included); None adds no op to the reader. skips: (records, frame ids, placeholder)
        of `bad_records.Skips.of`, or None; a skipped record is not read: its frames (as many as
        `lengths`, the episode lengths, give it) are the placeholder's, masked.
        """
        import tensorflow as tf

        parallel = tf.data.AUTOTUNE if parallel < 0 else parallel
        segments, _, perms = order.read_plan(start, stop)
        if order.block > 1 and perms is None:
            raise ValueError("a block-shuffled stream needs a stop draw")
        rows = bad_records.placeholder_rows(segments, skips[0] if skips else set(), lengths)
        placeholder = tf.constant(skips[2]["record"] if skips else b"")
        files = tf.constant(self.split.files)

        def records(file, record, count, lo, hi, skipped, frames):
            def tag(j, rec):
                return (rec, file, record + j, tf.where(j == 0, lo, 0), tf.where(j == count - 1, hi, -1),
                        skipped > 0, frames)

            real = tf.where(skipped > 0, tf.constant(0, tf.int64), count)
            pulled = tf.data.TFRecordDataset(files[file], buffer_size=_READ_BUFFER).skip(record).take(real)
            if counter is not None:
                pulled = _counted(pulled, counter, lambda _: [0, 0, 1])
            stand_in = tf.data.Dataset.from_tensors(placeholder).take(count - real)
            return pulled.concatenate(stand_in).enumerate().map(tag)

        # One column per field: slicing a [n, 5] table into a TFRecordDataset's skip/take crashes TF 2.22.
        plan = tf.data.Dataset.from_tensor_slices(tuple(rows.T))
        if counter is not None:
            plan = _counted(plan, counter, lambda file, record, *_: [1, record, 0])
        ds = plan.flat_map(records).map(self._episode_frames, num_parallel_calls=parallel, deterministic=True)
        ds = ds.unbatch()
        if order.block > 1:
            # One block buffered ahead, so a block boundary never stalls the consumer: ~2 blocks in memory.
            blocks = tf.data.Dataset.zip((ds.batch(order.block, drop_remainder=True),
                                          tf.data.Dataset.from_tensor_slices(perms))).prefetch(1)
            ds = blocks.flat_map(lambda block, perm: tf.data.Dataset.from_tensor_slices(perm).map(
                lambda i: tf.nest.map_structure(lambda x: x[i], block)))
        ds = ds.skip(start - order.block_start(start))
        return ds if stop is None else ds.take(stop - start)

    def episode_columns(self, roles, parallel=-1):
        """Iterator of (file index, {role: numpy [T, ...]}) per episode, whole split in canonical order."""
        import tensorflow as tf

        def select(file, record):
            episode = self.parse(record)
            length = tf.shape(self._get(episode, "action", None))[0]
            return file, {r: tf.cast(self._get(episode, r, length), tf.float32) for r in roles}

        files = tf.data.Dataset.range(len(self.split.files))
        ds = files.flat_map(lambda f: self._records(f).map(lambda r: (f, r)))
        parallel = tf.data.AUTOTUNE if parallel < 0 else parallel
        return ds.map(select, num_parallel_calls=parallel, deterministic=True).as_numpy_iterator()

    # ---- decoding ----
    def decode_frame(self, frame, skips=None):
        """Frame with raw bytes -> the batch form's fields (batch.py) by `transforms.raw_inputs`, the
        policy's own transforms: image resized, depth in metres sampled at the PEN's grid with its pixel
        coordinates, ee rotation as a matrix; `has_points`. Rows of a dataset without depth get zero
        depth (all points invalid) and identity cameras, so every dataset's frames stack. skips: as in
        `stream`; a skipped frame (one that does not decode) is decoded from the placeholder's bytes and
        masked."""
        import tensorflow as tf
        import tensorflow.experimental.numpy as tnp

        out = {k: frame[k] for k in ("actions", "action_mask", "dataset_index", "frame_id", "instruction")}
        out["skipped"] = frame.get("skipped", tf.constant(False))
        if skips and skips[1]:
            bad = tf.reduce_any(tf.equal(frame["frame_id"], tf.constant(skips[1])))
            out["skipped"] = tf.logical_or(out["skipped"], bad)
            out["action_mask"] = tf.logical_and(out["action_mask"], tf.logical_not(bad))
            frame = dict(frame, **{k: tf.where(bad, skips[2][k], frame[k]) for k in DEFERRED
                                   if k in self.fields and self.fields[k].encoded})
        if "state" in frame:
            out["state"] = frame["state"]
        image = frame["image"]
        if self.fields["image"].encoded:
            image = self.fields["image"].feature.decode_example(image)
        args = [tf.ensure_shape(image, self._shape("image"))]
        out["has_points"] = tf.constant(self.has_points)
        if self.has_points:
            depth = frame["depth"]
            if self.fields["depth"].encoded:
                depth = self.fields["depth"].feature.decode_example(depth)
            depth = transforms.decode_depth(tf.ensure_shape(depth, self._shape("depth")),
                                            self.config.data.depth_scale, batched=False, xp=tnp)
            args += [depth] + [tf.cast(frame[k], tf.float32) for k in ("intrinsics", "extrinsics", "ee_pos", "ee_rot")]
        if self._raw_inputs is None:   # XLA fuses the resize's gathers: less CPU per frame than tf.image.resize
            self._raw_inputs = tf.function(functools.partial(
                transforms.raw_inputs, self.config, ee_rot_format=self.features.ee_rot_format, xp=tnp),
                jit_compile=True, autograph=False)
        out.update(self._raw_inputs(*args))
        return out


def _counted(ds, counter, amount):
    """`ds` unchanged, with `amount(*element)` ([3] ints) added to `counter` as each element is pulled."""
    import tensorflow as tf

    def count(*element):
        add = counter.assign_add(tf.cast(tf.stack(amount(*element)), tf.int64))
        with tf.control_dependencies([add]):
            return tuple(tf.identity(x) for x in element) if len(element) > 1 else tf.identity(element[0])

    return ds.map(count)

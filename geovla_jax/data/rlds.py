"""One RLDS dataset on disk -> a tf.data stream of frames (trajectory transforms, then frame decoding).

Feature roles map to RLDS paths through `config.data.features` (see configs/libero.py): a path under
`steps/` is per step, any other path (e.g. `episode_metadata/camera_intrinsics`) is per episode and is
broadcast to every step; `path[a:b]` takes a slice of the last axis. Episodes are read with the steps
undecoded, so encoded fields (JPEG/PNG images, zlib depth) stay as bytes through the shuffle buffer and
are decoded per frame afterwards (`decode_frame`), the octo recipe: chunk and pad per trajectory, decode
per frame.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re

import numpy as np

ROLES = ("image", "depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot", "action", "instruction")
DEFERRED = ("image", "depth")          # decoded after the shuffle
_PATH = re.compile(r"^(?P<path>[^\[\]]+?)(\[(?P<start>-?\d*):(?P<stop>-?\d*)\])?$")


class DatasetError(ValueError):
    """A dataset cannot feed the model; the message names the dataset and feature at fault."""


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


def open_builder(name: str, data_dir: str):
    """The tfds builder of dataset `name` (a registered/prepared name in data_dir, or a directory)."""
    import tensorflow_datasets as tfds

    if os.path.isdir(name):
        return tfds.builder_from_directory(name)
    if not data_dir:
        raise DatasetError(f"dataset {name!r}: config.data.data_dir is empty and {name!r} is not a directory")
    base = os.path.join(data_dir, name.split(":")[0])
    if not os.path.isdir(base):
        present = sorted(os.listdir(data_dir)) if os.path.isdir(data_dir) else "no such directory"
        raise DatasetError(f"dataset {name!r} not found in data_dir {data_dir!r} (it has: {present})")
    return tfds.builder(name, data_dir=data_dir)


class RLDSSource:
    """One dataset: its builder, resolved fields, and tf.data transforms from episodes to frames."""

    def __init__(self, name: str, config, index: int = 0):
        self.name, self.config, self.index = name, config, index
        self._points = None
        d = config.data
        self.builder = open_builder(name, d.data_dir)
        self.split = d.split
        splits = self.builder.info.splits
        if self.split not in splits:
            raise DatasetError(f"dataset {name!r} has no split {self.split!r}; it has {sorted(splits)}")
        if splits[self.split].num_examples == 0:
            raise DatasetError(f"dataset {name!r} split {self.split!r} has no episodes")
        feats = self.builder.info.features
        specs = {role: d.features[role] for role in ROLES}
        specs.update({f"model_state{i}": p for i, p in enumerate(d.features.model_state)})
        raw_spec = self.builder.as_dataset(split=self.split, decoders=self.decoders()).element_spec
        self.fields = {}
        for role, spec in specs.items():
            parts, start, stop = parse_path(spec)
            feature = _lookup(feats, parts)
            if feature is None:
                raise DatasetError(f"dataset {name!r} has no feature {'/'.join(parts)!r} (role {role!r}); "
                                   f"it has: {', '.join(leaf_paths(feats))}")
            raw = raw_spec
            for part in parts:
                raw = raw[part]
            encoded = raw.dtype.name == "string" and np.dtype(feature.np_dtype).kind not in "OSU"
            self.fields[role] = Field(role, parts, start, stop, feature, parts[0] == "steps", encoded)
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

    def check_shapes(self):
        m = self.config.model
        want = {"intrinsics": (3, 3), "extrinsics": (4, 4), "ee_pos": (3,), "ee_rot": (3,),
                "action": (m.action_dim,), "instruction": ()}
        for role, shape in want.items():
            if self._shape(role) != shape:
                raise DatasetError(f"dataset {self.name!r}: feature {'/'.join(self.fields[role].parts)} "
                                   f"(role {role!r}) has shape {self._shape(role)}, expected {shape}")
        image = self._shape("image")
        if len(image) != 3 or image[-1] != 3:
            raise DatasetError(f"dataset {self.name!r}: image feature has shape {image}, expected [H, W, 3]")
        depth = self._shape("depth")
        if not (len(depth) == 2 or (len(depth) == 3 and depth[-1] == 1)):
            raise DatasetError(f"dataset {self.name!r}: depth feature has shape {depth}, expected [H, W]")
        state = sum(int(np.prod(self._shape(r))) for r in self.fields if r.startswith("model_state"))
        if state != m.state_dim:
            raise DatasetError(f"dataset {self.name!r}: data.features.model_state gives {state} dims, "
                               f"model.state_dim is {m.state_dim}")

    # ---- reading ----
    @staticmethod
    def decoders():
        import tensorflow_datasets as tfds

        return {"steps": tfds.decode.SkipDecoding()}

    def episodes(self, *, process_index=0, process_count=1, seed=0, shuffle=True):
        """This process's share of the episodes (contiguous ranges, so whole files where it can)."""
        import tensorflow_datasets as tfds

        split = self.split
        if process_count > 1:
            n = self.builder.info.splits[self.split].num_examples
            if n < process_count:
                raise DatasetError(f"dataset {self.name!r}: {n} episodes cannot be shared by {process_count} "
                                   "processes")
            split = tfds.even_splits(self.split, n=process_count, drop_remainder=False)[process_index]
        read = tfds.ReadConfig(shuffle_seed=seed, add_tfds_id=True, try_autocache=False,
                               enable_ordering_guard=False)   # ordered (disable_shuffling) datasets too
        return self.builder.as_dataset(split=split, decoders=self.decoders(), shuffle_files=shuffle,
                                       read_config=read)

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

    def episode_to_frames(self, episode):
        """Episode (raw columns) -> dataset of frames, each with its T-step action chunk and pad mask."""
        import tensorflow as tf

        chunk = self.config.model.chunk
        action_field = self.fields["action"]
        if not action_field.per_step:
            raise DatasetError(f"dataset {self.name!r}: the action feature must be per step (under steps/)")
        action = tf.cast(self._get(episode, "action", None), tf.float32)
        length = tf.shape(action)[0]
        steps = tf.range(length)
        index = steps[:, None] + tf.range(chunk)[None]
        frames = {
            "actions": tf.gather(action, tf.minimum(index, length - 1)),   # past the end: last action repeated
            "action_mask": index < length,
            "dataset_index": tf.fill([length], self.index),
            "frame_id": tf.strings.join([episode["tfds_id"], tf.strings.as_string(steps)], separator=":"),
        }
        for role in ROLES:
            if role != "action":
                frames[role] = self._get(episode, role, length)
        states = [tf.cast(self._get(episode, r, length), tf.float32) for r in sorted(self.fields)
                  if r.startswith("model_state")]
        if states:
            frames["state"] = tf.concat([tf.reshape(s, [length, -1]) for s in states], axis=-1)
        return tf.data.Dataset.from_tensor_slices(frames)

    def decode_frame(self, frame):
        """Frame with raw bytes -> model-ready tensors (image resized, point map or raw depth fields)."""
        import tensorflow as tf

        from geovla_jax.data import point_maps

        cfg = self.config
        d, m = cfg.data, cfg.model
        out = {k: frame[k] for k in ("actions", "action_mask", "dataset_index", "frame_id", "instruction")}
        if "state" in frame:
            out["state"] = frame["state"]
        image = frame["image"]
        if self.fields["image"].encoded:
            image = self.fields["image"].feature.decode_example(image)
        size = m.vlm.image_size
        if tuple(image.shape[:2]) != (size, size):
            image = tf.image.resize(image, (size, size), method="bilinear", antialias=True)
            image = tf.cast(tf.clip_by_value(tf.round(image), 0, 255), tf.uint8)
        out["image"] = tf.cast(image, tf.uint8)
        depth = frame["depth"]
        if self.fields["depth"].encoded:
            depth = self.fields["depth"].feature.decode_example(depth)
        depth = tf.cast(depth, tf.float32) * d.depth_scale
        if depth.shape.rank == 3:
            depth = depth[..., 0]
        ee_rot = point_maps.rotation_tf(frame["ee_rot"], d.features.ee_rot_format)
        if d.points_in_pipeline:
            if self._points is None:   # XLA-compiled: ~3x less CPU per frame than op-by-op tf
                self._points = tf.function(functools.partial(
                    point_maps.points_tf, size=m.pen.map_size, frame=m.point_frame, far_clip=d.far_clip,
                    workspace_min=tuple(d.workspace_min), workspace_max=tuple(d.workspace_max)),
                    jit_compile=True)
            out["points"], out["point_valid"] = self._points(
                depth, tf.cast(frame["intrinsics"], tf.float32), tf.cast(frame["extrinsics"], tf.float32),
                tf.cast(frame["ee_pos"], tf.float32), ee_rot)
        else:
            out.update(depth=depth, intrinsics=tf.cast(frame["intrinsics"], tf.float32),
                       extrinsics=tf.cast(frame["extrinsics"], tf.float32),
                       ee_pos=tf.cast(frame["ee_pos"], tf.float32), ee_rot=ee_rot)
        return out

    def frames(self, *, process_index=0, process_count=1, seed=0, shuffle=True, epochs=None):
        """Undecoded frames of this process's episodes, repeated `epochs` times (None = forever)."""
        ds = self.episodes(process_index=process_index, process_count=process_count, seed=seed, shuffle=shuffle)
        ds = ds.repeat(epochs)
        return ds.flat_map(self.episode_to_frames)

    def columns(self, roles):
        """Iterator of {role: numpy [N, ...]} per episode, for statistics (whole split, file order)."""
        import tensorflow as tf

        def select(episode):
            length = tf.shape(self._get(episode, "action", None))[0]
            return {r: tf.cast(self._get(episode, r, length), tf.float32) for r in roles}

        ds = self.builder.as_dataset(split=self.split, decoders=self.decoders(), shuffle_files=False)
        return ds.map(select, num_parallel_calls=tf.data.AUTOTUNE).as_numpy_iterator()

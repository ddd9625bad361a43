"""Writes episodes as a TFDS dataset in the "geovla RLDS format" (what `geovla_jax.sim.tools.generate` emits).

The format is the OpenVLA-style LIBERO RLDS layout extended with depth and camera fields, so one
feature map in the config (`config.data.features`) reads both this and OpenVLA's LIBERO data.

geovla RLDS format (one TFDS example = one episode; split 'train'):

  steps: tfds.features.Dataset, one element per control step (T steps), each
    observation/image              uint8   [H, W, 3]  main-camera RGB (encoded: 'jpeg' or 'png')
    observation/depth              float32 [H', W']   metres along the optical axis; NaN/inf/<=0 = no return
                                                      (stored as raw bytes, or zlib: `depth_encoding`)
    observation/camera_intrinsics  float32 [3, 3]     pinhole K of the depth image, (u, v) = (col, row)
    observation/camera_extrinsics  float32 [4, 4]     camera-to-base transform, OpenCV camera axes
                                                      (x right, y down, z forward)
    observation/state              float32 [8]        (ee x, y, z, roll, pitch, yaw, finger_left, finger_right);
                                                      ee rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (base <- ee)
    observation/<extra>            float32 [...]      optional, named by `observation_extras`
    observation/<image extra>      uint8   [H, W, 3]  optional, named by `image_extras` (e.g. a wrist camera),
                                                      encoded like the main image
    action                         float32 [7]        (dx, dy, dz, droll, dpitch, dyaw, gripper);
                                                      gripper +1 = close, -1 = open (LIBERO's raw RLDS sign)
    language_instruction           string
    reward, discount               float32 scalar     defaults: reward 1 on the last step of a successful
                                                      episode else 0; discount 1
    is_first, is_last, is_terminal bool scalar        defaults: first step / last step / last step and success
  episode_metadata:
    task_id, init_id               int32              task index in its suite, index of its initial state
    suite                          string             e.g. 'libero_spatial'
    success                        bool               whether the episode reached the goal

Input episode dicts hold the steps as columns (arrays with a leading T axis), e.g.
`{'steps': {'observation': {'image': uint8[T,H,W,3], ...}, 'action': float32[T,7],
'language_instruction': str or [T] str, ...}, 'episode_metadata': {...}}`.
"""

from __future__ import annotations

import os
from typing import Iterable, Mapping

import numpy as np

from geovla_jax.shared.errors import EpisodeFormatError  # noqa: F401  (re-exported)

STATE_DIM = 8
ACTION_DIM = 7
METADATA_DEFAULTS = {"task_id": 0, "init_id": 0, "suite": "", "success": True}


def rlds_features(image_shape, depth_shape, *, state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM,
                  image_encoding: str = "jpeg", depth_encoding: str = "bytes",
                  observation_extras: Mapping[str, tuple] | None = None,
                  image_extras: Mapping[str, tuple] | None = None):
    """The tfds FeaturesDict of the geovla RLDS format (shapes per step)."""
    import tensorflow_datasets as tfds

    feats = tfds.features
    obs = {
        "image": feats.Image(shape=tuple(image_shape), dtype=np.uint8, encoding_format=image_encoding),
        "depth": feats.Tensor(shape=tuple(depth_shape), dtype=np.float32, encoding=depth_encoding),
        "camera_intrinsics": feats.Tensor(shape=(3, 3), dtype=np.float32),
        "camera_extrinsics": feats.Tensor(shape=(4, 4), dtype=np.float32),
        "state": feats.Tensor(shape=(state_dim,), dtype=np.float32),
    }
    for key, shape in (observation_extras or {}).items():
        if key in obs:
            raise ValueError(f"rlds_features: observation extra {key!r} clashes with a standard field")
        obs[key] = feats.Tensor(shape=tuple(shape), dtype=np.float32)
    for key, shape in (image_extras or {}).items():
        if key in obs:
            raise ValueError(f"rlds_features: image extra {key!r} clashes with another field")
        obs[key] = feats.Image(shape=tuple(shape), dtype=np.uint8, encoding_format=image_encoding)
    steps = feats.Dataset({
        "observation": feats.FeaturesDict(obs),
        "action": feats.Tensor(shape=(action_dim,), dtype=np.float32),
        "language_instruction": feats.Text(),
        "reward": feats.Scalar(dtype=np.float32),
        "discount": feats.Scalar(dtype=np.float32),
        "is_first": feats.Scalar(dtype=np.bool_),
        "is_last": feats.Scalar(dtype=np.bool_),
        "is_terminal": feats.Scalar(dtype=np.bool_),
    })
    metadata = feats.FeaturesDict({
        "task_id": feats.Scalar(dtype=np.int32),
        "init_id": feats.Scalar(dtype=np.int32),
        "suite": feats.Text(),
        "success": feats.Scalar(dtype=np.bool_),
    })
    return feats.FeaturesDict({"steps": steps, "episode_metadata": metadata})


def _column(where: str, value, shape: tuple, dtype, length: int | None) -> np.ndarray:
    """`value` as an array [T, *shape] of `dtype`, or EpisodeFormatError naming `where`."""
    arr = np.asarray(value)
    if length is not None and (arr.ndim == 0 or arr.shape[0] != length):
        raise EpisodeFormatError(f"{where}: expected {length} steps, got shape {arr.shape}")
    if tuple(arr.shape[1:]) != tuple(shape):
        raise EpisodeFormatError(f"{where}: expected shape [T, {', '.join(map(str, shape))}], got {arr.shape}")
    if np.dtype(dtype) == np.uint8 and arr.dtype != np.uint8:
        raise EpisodeFormatError(f"{where}: expected uint8, got {arr.dtype}")
    return arr.astype(dtype, copy=False)


def encode_episode(episode: Mapping, index: int, *, image_shape, depth_shape, state_dim: int = STATE_DIM,
                   action_dim: int = ACTION_DIM, observation_extras: Mapping[str, tuple] | None = None,
                   image_extras: Mapping[str, tuple] | None = None) -> dict:
    """Validate one episode dict and fill the defaulted fields; returns the example tfds encodes."""
    where = f"episode {index}"
    if not isinstance(episode, Mapping) or "steps" not in episode:
        raise EpisodeFormatError(f"{where}: expected a dict with 'steps', got "
                                 f"{sorted(episode) if isinstance(episode, Mapping) else type(episode).__name__}")
    steps = episode["steps"]
    if "observation" not in steps or "action" not in steps:
        raise EpisodeFormatError(f"{where}: steps need 'observation' and 'action'; got {sorted(steps)}")
    obs_in = steps["observation"]
    action = np.asarray(steps["action"])
    if action.ndim != 2 or action.shape[0] == 0:
        raise EpisodeFormatError(f"{where}: steps/action must be [T, {action_dim}] with T >= 1, got {action.shape}")
    length = action.shape[0]
    wanted = {
        "image": (tuple(image_shape), np.uint8),
        "depth": (tuple(depth_shape), np.float32),
        "camera_intrinsics": ((3, 3), np.float32),
        "camera_extrinsics": ((4, 4), np.float32),
        "state": ((state_dim,), np.float32),
    }
    wanted.update({k: (tuple(s), np.float32) for k, s in (observation_extras or {}).items()})
    wanted.update({k: (tuple(s), np.uint8) for k, s in (image_extras or {}).items()})
    missing = sorted(set(wanted) - set(obs_in))
    if missing:
        raise EpisodeFormatError(f"{where}: steps/observation is missing {missing}; it has {sorted(obs_in)}")
    unknown = sorted(set(obs_in) - set(wanted))
    if unknown:
        raise EpisodeFormatError(f"{where}: steps/observation has unknown fields {unknown} "
                                 "(declare them with observation_extras or image_extras)")
    obs = {k: _column(f"{where}: steps/observation/{k}", obs_in[k], s, d, length) for k, (s, d) in wanted.items()}

    meta = dict(METADATA_DEFAULTS)
    meta_in = episode.get("episode_metadata", {}) or {}
    unknown = sorted(set(meta_in) - set(METADATA_DEFAULTS))
    if unknown:
        raise EpisodeFormatError(f"{where}: episode_metadata has unknown fields {unknown}; "
                                 f"known: {sorted(METADATA_DEFAULTS)}")
    meta.update(meta_in)
    success = bool(meta["success"])

    instr = steps.get("language_instruction", "")
    if isinstance(instr, (str, bytes)):
        instr = [instr] * length
    instr = [s.decode() if isinstance(s, bytes) else str(s) for s in instr]
    if len(instr) != length:
        raise EpisodeFormatError(f"{where}: steps/language_instruction has {len(instr)} entries for {length} steps")

    last = np.arange(length) == length - 1
    defaults = {
        "reward": (last & success).astype(np.float32),
        "discount": np.ones(length, np.float32),
        "is_first": np.arange(length) == 0,
        "is_last": last,
        "is_terminal": last & success,
    }
    scalars = {}
    for key, default in defaults.items():
        value = steps.get(key, default)
        scalars[key] = _column(f"{where}: steps/{key}", value, (), default.dtype, length)
    unknown = sorted(set(steps) - {"observation", "action", "language_instruction", *defaults})
    if unknown:
        raise EpisodeFormatError(f"{where}: steps has unknown fields {unknown}")
    return {
        "steps": {
            "observation": obs,
            "action": _column(f"{where}: steps/action", action, (action_dim,), np.float32, length),
            "language_instruction": instr,
            **scalars,
        },
        "episode_metadata": {
            "task_id": np.int32(meta["task_id"]), "init_id": np.int32(meta["init_id"]),
            "suite": str(meta["suite"]), "success": success,
        },
    }


def write_rlds_dataset(episodes: Iterable[dict], *, data_dir, name: str, version: str = "1.0.0",
                       image_shape, depth_shape, state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM,
                       image_encoding: str = "jpeg", depth_encoding: str = "bytes",
                       observation_extras: Mapping[str, tuple] | None = None,
                       image_extras: Mapping[str, tuple] | None = None,
                       split: str = "train", description: str | None = None) -> str:
    """Write `episodes` (streamed, one at a time) as TFDS dataset `name`; returns its directory.

    The result reads with `tfds.builder_from_directory(path)` or `tfds.builder(name, data_dir=data_dir)`.
    Episode order on disk is the iteration order (TFDS's key shuffling is off), so the trainer's seeded
    shuffle is the only randomness. `image_encoding='png'` keeps pixels exact (jpeg is smaller, faster).
    `depth_encoding`: 'bytes' (raw float32, fastest to read), 'zlib' (lossless, smaller on disk and in the
    shuffle buffer, slower to read) or 'none' (a float list per pixel, slowest to parse).
    Raises EpisodeFormatError naming the episode and field when one is malformed, ValueError if no episodes.
    """
    import tensorflow_datasets as tfds

    if image_encoding not in ("jpeg", "png"):
        raise ValueError(f"write_rlds_dataset: image_encoding must be 'jpeg' or 'png', got {image_encoding!r}")
    if len(tuple(image_shape)) != 3 or tuple(image_shape)[-1] != 3:
        raise ValueError(f"write_rlds_dataset: image_shape must be (H, W, 3), got {tuple(image_shape)}")
    if depth_encoding not in ("bytes", "zlib", "none"):
        raise ValueError(f"write_rlds_dataset: depth_encoding must be bytes, zlib or none, got {depth_encoding!r}")
    if len(tuple(depth_shape)) != 2:
        raise ValueError(f"write_rlds_dataset: depth_shape must be (H, W), got {tuple(depth_shape)}")
    count = [0]

    def examples():
        for i, episode in enumerate(episodes):
            count[0] += 1
            yield f"{i:08d}", encode_episode(episode, i, image_shape=image_shape, depth_shape=depth_shape,
                                             state_dim=state_dim, action_dim=action_dim,
                                             observation_extras=observation_extras, image_extras=image_extras)
        if not count[0]:
            raise ValueError(f"write_rlds_dataset({name!r}): no episodes to write")

    os.makedirs(os.fspath(data_dir), exist_ok=True)
    builder = tfds.dataset_builders.store_as_tfds_dataset(
        name=name, version=version, data_dir=os.fspath(data_dir),
        features=rlds_features(image_shape, depth_shape, state_dim=state_dim, action_dim=action_dim,
                               image_encoding=image_encoding, depth_encoding=depth_encoding,
                               observation_extras=observation_extras, image_extras=image_extras),
        split_datasets={split: examples()},
        description=description or "geovla RLDS format (see geovla_jax/data/rlds_writer.py)",
        disable_shuffling=True,
    )
    return os.fspath(builder.data_dir)

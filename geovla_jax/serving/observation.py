"""The observation a policy acts on: its contract, its validation, and its numeric part for the device.

Kept apart from the policy so that the server and any client-side check share one definition of a
valid request, and a bad one fails on the host naming the key, before anything reaches a jit.

Observation dict of `act` (batched numpy arrays, B rows):
  image              uint8   [B, H, W, 3]  RGB, any H, W: resized to the VLM's size inside the jit
                                           (transforms.resize_image, as in training)
  depth              float   [B, Hd, Wd]   metres along the optical axis, any resolution (the point map
                                           samples nearest pixels); NaN / inf / <= 0 / beyond the far clip
                                           are masked, never propagated
  camera_intrinsics  float   [B, 3, 3]     K of the depth image
  camera_extrinsics  float   [B, 4, 4]     camera -> robot base
  state              float   [B, >=6]      ee xyz, ee rotation (config.data.features.ee_rot_format:
                                           roll/pitch/yaw or axis-angle), fingers...   -- or instead:
  ee_pos [B, 3] and ee_rot [B, 3] (same format) or [B, 3, 3] (rotation matrix, base <- ee)
  instruction        list[str] of B strings (or one str for every row)
  model_state        float   [B, S]        only when config.model.state_dim > 0 (raw, normalised here);
                                           default: config.data.features.model_state read from the keys above
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from geovla_jax.data.rlds import parse_path
from geovla_jax.shared.errors import ObservationError

OBSERVATION_KEYS = ("image", "depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot")   # device_inputs' names, in act's order
NUMERIC_KEYS = ("image", "depth", "camera_intrinsics", "camera_extrinsics", "state", "ee_pos", "ee_rot",
                "model_state")


def _shape(obs, key):
    return tuple(np.shape(obs[key]))


def validate_observation(obs: Mapping, config) -> int:
    """Check `obs` against the contract above; returns B. Raises ObservationError naming the key."""
    if not isinstance(obs, Mapping):
        raise ObservationError(f"observation must be a dict of arrays, got {type(obs).__name__}")
    required = ["image", "depth", "camera_intrinsics", "camera_extrinsics", "instruction"]
    missing = [k for k in required if k not in obs]
    if "state" not in obs and not ("ee_pos" in obs and "ee_rot" in obs):
        missing.append("state (or ee_pos and ee_rot)")
    if missing:
        raise ObservationError(f"observation is missing {missing}; it has {sorted(obs)}")
    for key in NUMERIC_KEYS:
        if key in obs and np.asarray(obs[key]).dtype.kind not in "biuf":
            raise ObservationError(f"observation[{key!r}] must be numeric, got dtype {np.asarray(obs[key]).dtype}")
    image = _shape(obs, "image")
    if len(image) != 4 or image[-1] != 3:
        raise ObservationError(f"observation['image'] must be [B, H, W, 3] uint8, got shape {image}")
    if np.asarray(obs["image"]).dtype != np.uint8:
        raise ObservationError(f"observation['image'] must be uint8, got {np.asarray(obs['image']).dtype}")
    b = image[0]
    expect = {"camera_intrinsics": (b, 3, 3), "camera_extrinsics": (b, 4, 4)}
    if "state" in obs:
        if len(_shape(obs, "state")) != 2 or _shape(obs, "state")[0] != b or _shape(obs, "state")[1] < 6:
            raise ObservationError(f"observation['state'] must be [B={b}, >=6] (ee xyz, ee rotation, ...), "
                                   f"got {_shape(obs, 'state')}")
    else:
        expect["ee_pos"] = (b, 3)
        if _shape(obs, "ee_rot") not in ((b, 3), (b, 3, 3)):
            raise ObservationError(f"observation['ee_rot'] must be [B={b}, 3] or [B={b}, 3, 3], "
                                   f"got {_shape(obs, 'ee_rot')}")
    if config.model.state_dim and "model_state" in obs:
        expect["model_state"] = (b, config.model.state_dim)
    for key, shape in expect.items():
        if _shape(obs, key) != shape:
            raise ObservationError(f"observation[{key!r}] must have shape {shape}, got {_shape(obs, key)}")
    depth = _shape(obs, "depth")
    if len(depth) != 3 or depth[0] != b:
        raise ObservationError(f"observation['depth'] must be [B={b}, H, W] metres, got shape {depth}")
    for key in ("camera_intrinsics", "camera_extrinsics", "state", "ee_pos", "ee_rot", "model_state"):
        if key in obs and not np.isfinite(np.asarray(obs[key], np.float64)).all():
            raise ObservationError(f"observation[{key!r}] has non-finite values")
    instruction = obs["instruction"]
    if not isinstance(instruction, str):
        if np.asarray(instruction).dtype.kind not in "USO":
            raise ObservationError(f"observation['instruction'] must be a str or B strings, got dtype "
                                   f"{np.asarray(instruction).dtype}")
        instruction = list(np.asarray(instruction).reshape(-1))
        if len(instruction) != b:
            raise ObservationError(f"observation['instruction'] has {len(instruction)} strings for B={b} rows")
    return b


def instructions(obs, b) -> list[str]:
    value = obs["instruction"]
    if isinstance(value, str):
        return [value] * b
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(value).reshape(-1)]


def device_inputs(obs, config) -> dict:
    """The numeric part of an observation as float32/uint8 numpy arrays, in policy key names."""
    out = {"image": np.asarray(obs["image"], np.uint8),
           "depth": np.asarray(obs["depth"], np.float32),
           "intrinsics": np.asarray(obs["camera_intrinsics"], np.float32),
           "extrinsics": np.asarray(obs["camera_extrinsics"], np.float32)}
    if "state" in obs:
        state = np.asarray(obs["state"], np.float32)
        out["ee_pos"], out["ee_rot"] = state[:, :3], state[:, 3:6]
    else:
        out["ee_pos"] = np.asarray(obs["ee_pos"], np.float32)
        out["ee_rot"] = np.asarray(obs["ee_rot"], np.float32)
    if config.model.state_dim:
        out["model_state"] = model_state(obs, config)
    return out


def model_state(obs, config) -> np.ndarray:
    """The condition state [B, S]: obs['model_state'], else config.data.features.model_state's paths read
    from the observation by their last name (e.g. 'steps/observation/state[0:3]' -> obs['state'][:, 0:3])."""
    if "model_state" in obs:
        return np.asarray(obs["model_state"], np.float32)
    parts = []
    for spec in config.data.features.model_state:
        path, start, stop = parse_path(spec)
        if path[-1] not in obs:
            raise ObservationError(f"observation is missing 'model_state' (or {path[-1]!r} for the config's "
                                   f"model_state path {spec!r})")
        value = np.asarray(obs[path[-1]], np.float32)
        parts.append(value.reshape(len(value), -1)[:, start:stop])
    state = np.concatenate(parts, axis=-1) if parts else np.zeros((len(obs["image"]), 0), np.float32)
    if state.shape[1] != config.model.state_dim:
        raise ObservationError(f"model state from {tuple(config.data.features.model_state)} has {state.shape[1]} "
                               f"dims, config.model.state_dim is {config.model.state_dim}")
    return state

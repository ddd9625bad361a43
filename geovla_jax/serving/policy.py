"""GeoVLA as a policy: raw RGB-D observations in, un-normalised [B, 16, 7] action chunks out.

Everything between the host's arrays and the actions is one `jax.jit` function per batch shape: the
training data's own transforms (geovla_jax/shared/transforms.py: `raw_inputs` resizes the image, samples depth
at the PEN's grid, turns the rotation into a matrix; `model_inputs` makes the point map, as the train
step does) -> VLM + PEN -> DDIM (10 steps) with classifier-free guidance (1.5) -> un-normalisation with
the dataset statistics. Only the prompt is tokenized on the host (strings cannot enter a jit).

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

How chunks become one action per control step (open loop, CogACT's adaptive ensemble) is the
evaluation's business: geovla_jax/serving/strategies.py.
"""

from __future__ import annotations

import logging
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.shared import transforms
from geovla_jax.data import normalization
from geovla_jax.shared.errors import ObservationError  # noqa: F401  (re-exported: policy.ObservationError)
from geovla_jax.serving import inference_form
from geovla_jax.models.geovla import GeoVLA, sample_actions

log = logging.getLogger(__name__)
OBSERVATION_KEYS = ("image", "depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot")   # `_device_inputs` names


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
        instruction = list(np.asarray(instruction).reshape(-1))
        if len(instruction) != b:
            raise ObservationError(f"observation['instruction'] has {len(instruction)} strings for B={b} rows")
    return b


def _instructions(obs, b) -> list[str]:
    value = obs["instruction"]
    if isinstance(value, str):
        return [value] * b
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(value).reshape(-1)]


def _device_inputs(obs, config) -> dict:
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
    from geovla_jax.data.rlds import parse_path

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


class GeoVLAPolicy:
    """A trained GeoVLA with its statistics and tokenizer; `act(obs)` -> raw actions [B, T, 7]."""

    def __init__(self, config, params, stats: dict, tokenizer=None, *, dataset: str | None = None,
                 num_steps: int | None = None, cfg_scale: float | None = None, seed: int = 0):
        """params: the trained params ({'params': ...}, as a checkpoint or `init_params` gives them, float32
        or not, host or device). They are turned once into the inference form (models/inference_form.py:
        weights cast to config.model.inference.param_dtype, layers unstacked, projections fused) and kept
        as `self.params`; the caller's arrays are not referenced afterwards."""
        from geovla_jax.data.tokenizer import config_tokenizer

        self.config = config
        self.model_config = inference_form.inference_config(config)   # the form `self.model` is built from
        self.params = inference_form.inference_params(config, params)
        if dataset is not None:
            if dataset not in stats:
                raise ValueError(f"GeoVLAPolicy: no statistics for dataset {dataset!r}; have {sorted(stats)}")
            stats = stats[dataset]
        self.stats = normalization.dataset_stats(stats)   # one dataset's entry (un-normalisation bounds)
        self.tokenizer = tokenizer if tokenizer is not None else config_tokenizer(config)
        self.num_steps = config.diffusion.num_inference_steps if num_steps is None else num_steps
        self.cfg_scale = config.model.cfg_scale if cfg_scale is None else cfg_scale
        self.model = GeoVLA(self.model_config.model)
        self.seed = seed
        self._calls = 0
        self._act = jax.jit(self._act_device)

    # ---- loading ----
    @classmethod
    def load(cls, checkpoint_dir: str, step: int | None = None, **kwargs) -> "GeoVLAPolicy":
        """From a training work dir (or its `checkpoints/` dir): params of `step` (default latest) only."""
        from geovla_jax import checkpoints

        config, stats, manager, step = checkpoints.load_for_inference(checkpoint_dir, step)
        try:
            params = checkpoints.restore_params(manager, step, config)
            assets = checkpoints.read_assets(manager, step)
        finally:
            manager.close()
        log.info("loaded step %d from %s", step, checkpoint_dir)
        if kwargs.get("tokenizer") is None:
            kwargs["tokenizer"] = checkpoints.checkpoint_tokenizer(config, assets)
        return cls(config, params, stats, **kwargs)

    # ---- acting ----
    def _act_device(self, params, inputs):
        """The jitted part of `act`: `prepare`'s arrays plus rng_seed (int32 []) and rng_fold (int32 [],
        -1 = none) -> raw actions [B, T, 7]. The key is PRNGKey(rng_seed), folded with rng_fold when >= 0."""
        c = self.model_config
        key = jax.random.PRNGKey(inputs["rng_seed"])
        key = jnp.where(inputs["rng_fold"] >= 0, jax.random.fold_in(key, jnp.maximum(inputs["rng_fold"], 0)), key)
        rot_format = "matrix" if inputs["ee_rot"].ndim == 3 else c.data.features.ee_rot_format
        batch = transforms.raw_inputs(c, *(inputs[k] for k in OBSERVATION_KEYS), ee_rot_format=rot_format, xp=jnp)
        batch.update(input_ids=inputs["input_ids"], attention_mask=inputs["attention_mask"])
        batch = transforms.model_inputs(batch, c, xp=jnp)
        if "model_state" in inputs:
            batch["state"] = normalization.normalize_state(inputs["model_state"], self.stats)
        normalised = sample_actions(self.model, params, batch, key, c, num_steps=self.num_steps,
                                    cfg_scale=self.cfg_scale)
        return normalization.unnormalize_actions(normalised, self.stats)

    def prepare(self, obs: Mapping, seed: int | None = None) -> dict:
        """Validated, tokenized device inputs of an observation (the host side of `act`), with the key of
        `seed` (None: the next key of the policy's own stream, which this call then advances)."""
        b = validate_observation(obs, self.config)
        inputs = _device_inputs(obs, self.config)
        ids, mask = self.tokenizer.encode_batch(_instructions(obs, b), self.config.model.vlm.max_text_len)
        inputs["input_ids"], inputs["attention_mask"] = np.asarray(ids, np.int32), np.asarray(mask, bool)
        if seed is not None and not -2**31 <= seed < 2**31:
            raise ValueError(f"GeoVLAPolicy: seed must be a 32-bit signed int, got {seed}")
        if seed is None:
            inputs["rng_seed"], inputs["rng_fold"] = np.int32(self.seed), np.int32(self._calls)
            self._calls += 1
        else:
            inputs["rng_seed"], inputs["rng_fold"] = np.int32(seed), np.int32(-1)
        return inputs

    def act(self, obs: Mapping, seed: int | None = None) -> np.ndarray:
        """Raw actions [B, T, 7] (float32) for a batch of observations: host-side checks and tokenization,
        then one jitted call (one transfer each way, no other dispatch).

        seed: the diffusion noise of this call; None draws the next key of the policy's own stream
        (a fresh policy with the same `seed` argument reproduces the same sequence of calls).
        """
        return np.asarray(self._act(self.params, self.prepare(obs, seed)))

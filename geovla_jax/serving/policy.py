"""GeoVLA as a policy: raw RGB-D observations in, un-normalised [B, 16, 7] action chunks out.

Everything between the host's arrays and the actions is one `jax.jit` function per batch shape: the
training data's own transforms (geovla_jax/shared/transforms.py: `raw_inputs` resizes the image, samples depth
at the PEN's grid, turns the rotation into a matrix; `model_inputs` makes the point map, as the train
step does) -> VLM + PEN -> DDIM (10 steps) with classifier-free guidance (1.5) -> un-normalisation with
the dataset statistics. Only the prompt is tokenized on the host (strings cannot enter a jit).

The observation `act` takes is documented, and checked, in serving/observation.py.

How chunks become one action per control step (open loop, CogACT's adaptive ensemble) is the
evaluation's business: geovla_jax/serving/strategies.py.
"""

from __future__ import annotations

import logging
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.shared import compiling, transforms
from geovla_jax.data import normalization
from geovla_jax.serving.observation import OBSERVATION_KEYS, device_inputs, instructions, validate_observation
from geovla_jax.serving import inference_form
from geovla_jax.models.geovla import GeoVLA, sample_actions

log = logging.getLogger(__name__)


class GeoVLAPolicy:
    """A trained GeoVLA with its statistics and tokenizer; `act(obs)` -> raw actions [B, T, 7]."""

    def __init__(self, config, params, stats: dict, tokenizer=None, *, dataset: str | None = None,
                 num_steps: int | None = None, cfg_scale: float | None = None, seed: int = 0):
        """params: the trained params ({'params': ...}, as a checkpoint or `init_params` gives them, float32
        or not, host or device). They are turned once into the inference form (serving/inference_form.py:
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
        self._act = compiling.jit(self._act_device)

    # ---- loading ----
    @classmethod
    def load(cls, checkpoint_dir: str, step: int | None = None, **kwargs) -> "GeoVLAPolicy":
        """From a training work dir (or its `checkpoints/` dir): params of `step` (default latest) only."""
        from geovla_jax import checkpoints

        config, stats, manager, step = checkpoints.load_for_inference(checkpoint_dir, step)
        try:   # the small files first: a missing tokenizer fails before any tensor is read
            if kwargs.get("tokenizer") is None:
                kwargs["tokenizer"] = checkpoints.checkpoint_tokenizer(
                    config, checkpoints.read_assets(manager, step), f"{manager.directory}/{step}")
            params = checkpoints.restore_params(manager, step, config)
        finally:
            manager.close()
        log.info("loaded step %d from %s", step, checkpoint_dir)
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
        inputs = device_inputs(obs, self.config)
        ids, mask = self.tokenizer.encode_batch(instructions(obs, b), self.config.model.vlm.max_text_len)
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

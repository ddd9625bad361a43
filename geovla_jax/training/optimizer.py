"""AdamW with global-norm clipping and the learning-rate schedule; which parameters are frozen (no update).

The paper trains at a constant learning rate, which stays the default (`train.lr_schedule =
"constant"`, `train.warmup_steps = 0`: a plain float, nothing to log per step). A linear warmup and a
cosine decay to `train.lr * train.final_lr_ratio` at `train.steps` are options.
"""

from __future__ import annotations

import re

import jax
import optax

from geovla_jax.shared.errors import ConfigError

SCHEDULES = ("constant", "cosine")


def frozen_prefixes(config) -> tuple:
    """Parameter path prefixes that the config freezes (vision backbones and/or the LLM)."""
    v = config.model.vlm
    out = []
    if v.freeze_vision:
        out += ["params/vlm/dino", "params/vlm/siglip"]
    if v.freeze_llm:
        out += ["params/vlm/llm"]
    return tuple(out)


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def trainable_mask(params, config):
    """Pytree of bools: False for frozen parameters."""
    prefixes = frozen_prefixes(config)
    return jax.tree_util.tree_map_with_path(
        lambda p, _: not any(re.match(re.escape(pre), _path_str(p)) for pre in prefixes), params)


def learning_rate(config):
    """A float (constant, no warmup) or an optax schedule step -> lr."""
    t = config.train
    if t.lr_schedule not in SCHEDULES:
        raise ConfigError(f"config.train.lr_schedule={t.lr_schedule!r}: use one of {SCHEDULES}")
    if t.warmup_steps < 0 or (t.warmup_steps and t.warmup_steps >= t.steps):
        raise ConfigError(f"config.train.warmup_steps={t.warmup_steps} must be in [0, train.steps={t.steps})")
    if t.lr_schedule == "constant":
        if not t.warmup_steps:
            return t.lr
        return optax.join_schedules([optax.linear_schedule(0.0, t.lr, t.warmup_steps), optax.constant_schedule(t.lr)],
                                    [t.warmup_steps])
    return optax.warmup_cosine_decay_schedule(0.0, t.lr, t.warmup_steps, max(t.steps, t.warmup_steps + 1),
                                              end_value=t.lr * t.final_lr_ratio)


def has_schedule(config) -> bool:
    """Whether the learning rate changes over the run (and so is worth logging)."""
    return callable(learning_rate(config))


def make_optimizer(config, params):
    """The optimizer of `config` for a params tree (abstract is enough): frozen parts get `set_to_zero`
    (no update and no moments), the rest AdamW."""
    t = config.train
    adamw = optax.chain(optax.clip_by_global_norm(t.grad_clip),
                        optax.adamw(learning_rate(config), b1=0.9, b2=0.999, eps=1e-8, weight_decay=t.weight_decay))
    if not frozen_prefixes(config):
        return adamw
    labels = jax.tree.map(lambda m: "train" if m else "frozen", trainable_mask(params, config))
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)

"""Action/state normalisation from dataset statistics (numpy or jax.numpy, same code for both).

Actions [..., 7]: the first six dimensions map [q01, q99] -> [-1, 1] and are clipped; the gripper (last
dimension) is binarised: +1 = close, -1 = open, whatever the dataset's raw convention. The statistics
record the raw values of both gripper states (`stats['gripper'] = {'open': v, 'close': v}`, from the
dataset's min/max and `config.data.gripper_close_is_max`), so `unnormalize_actions` maps a model's +1
back to the dataset's "close" value (generated data and LIBERO's raw RLDS: +1) and -1 to its "open" value
(-1; 0 for datasets stored as 0 = open / 1 = close, or 1 for 1 = open datasets with close_is_max False).
"""

from __future__ import annotations

import numpy as np

EPS = 1e-8


def _xp(x):
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import jax.numpy as jnp

    return jnp


def dataset_stats(stats: dict) -> dict:
    """One dataset's entry: `stats` itself, or the only entry of a {dataset_name: entry} dict."""
    if "action" in stats:
        return stats
    entries = [v for v in stats.values() if isinstance(v, dict) and "action" in v]
    if len(entries) != 1:
        raise ValueError(f"normalization: pass one dataset's statistics; got entries for {sorted(stats)}")
    return entries[0]


def _bounds(actions, stats):
    """(xp, stats entry, actions as float32, q01 [D], q99 [D]) for the array library of `actions`."""
    s = dataset_stats(stats)
    xp = _xp(actions)
    low = xp.asarray(s["action"]["q01"], dtype=xp.float32)
    high = xp.asarray(s["action"]["q99"], dtype=xp.float32)
    return xp, s, xp.asarray(actions, dtype=xp.float32), low, high


def normalize_actions(actions, stats):
    """Raw actions [..., D] -> [-1, 1] (deltas clipped, gripper exactly +-1)."""
    xp, s, actions, low, high = _bounds(actions, stats)
    if actions.shape[-1] != low.shape[-1]:
        raise ValueError(f"normalize_actions: actions have {actions.shape[-1]} dims, statistics {low.shape[-1]}")
    span = high - low
    scaled = xp.where(span > EPS, 2 * (actions - low) / xp.where(span > EPS, span, 1.0) - 1, 0.0)
    scaled = xp.clip(scaled, -1.0, 1.0)
    grip = actions[..., -1]
    close = xp.abs(grip - s["gripper"]["close"]) <= xp.abs(grip - s["gripper"]["open"])
    grip = xp.where(close, 1.0, -1.0).astype(xp.float32)
    return xp.concatenate([scaled[..., :-1], grip[..., None]], axis=-1)


def unnormalize_actions(actions, stats):
    """Normalised actions [..., D] -> raw units; gripper > 0 -> the dataset's close value, else open."""
    xp, s, actions, low, high = _bounds(actions, stats)
    raw = (xp.clip(actions, -1.0, 1.0) + 1) / 2 * (high - low) + low
    grip = xp.where(actions[..., -1] > 0, s["gripper"]["close"], s["gripper"]["open"]).astype(xp.float32)
    return xp.concatenate([raw[..., :-1], grip[..., None]], axis=-1)


def normalize_state(state, stats):
    """Raw model state [..., S] -> z-scores with the dataset's mean/std (std floor 1e-6)."""
    s = dataset_stats(stats)
    if "state" not in s:
        raise ValueError("normalize_state: statistics have no 'state' entry (config.data.features.model_state empty?)")
    xp = _xp(state)
    mean = xp.asarray(s["state"]["mean"], dtype=xp.float32)
    std = xp.asarray(s["state"]["std"], dtype=xp.float32)
    return ((xp.asarray(state, dtype=xp.float32) - mean) / xp.maximum(std, 1e-6)).astype(xp.float32)


def summarize(values: np.ndarray) -> dict:
    """Per-dimension q01/q99/mean/std/min/max of values [N, D] as JSON-ready lists."""
    values = np.asarray(values, np.float64)
    return {
        "q01": np.quantile(values, 0.01, axis=0).tolist(),
        "q99": np.quantile(values, 0.99, axis=0).tolist(),
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "min": values.min(0).tolist(),
        "max": values.max(0).tolist(),
    }


def gripper_values(gripper: np.ndarray, close_is_max: bool = True) -> dict:
    """Raw open/close values of a dataset's gripper dimension [N]."""
    lo, hi = float(np.min(gripper)), float(np.max(gripper))
    return {"open": lo, "close": hi} if close_is_max else {"open": hi, "close": lo}

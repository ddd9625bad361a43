"""The batch contract: the one form every source produces and the train step takes, and the model's input.

One place names every key, so that the tf.data pipeline, the in-memory and synthetic sources produce
the same thing, and a wrong batch fails here with the key and shape named instead of deep inside a
jitted function. Whatever the source, the batch carries depth, not a point map: the train step (and
`GeoVLAPolicy.act`, from an observation) turns it into one with `transforms.model_inputs`, the one
definition, so the loader and the policy cannot drift.

Batch (B = batch, S = vlm image size, P = point map size, L = text length, T = chunk, D = action dim):
  image          uint8   [B, S, S, 3]   main-camera RGB, resized (transforms.resize_image)
  depth          float32 [B, P, P]      metres at the PEN's pixel grid (transforms.sample_depth: nearest
                                        pixels of the source depth); 0 on rows without depth
  pixel_u        float32 [B, P]         source column (u) of each sampled column, so depth maps of any
  pixel_v        float32 [B, P]         resolution batch together; source row (v) of each sampled row
  intrinsics     float32 [B, 3, 3]      K of the source depth image
  extrinsics     float32 [B, 4, 4]      camera -> robot base
  ee_pos         float32 [B, 3]         end-effector position in the base frame
  ee_rot         float32 [B, 3, 3]      end-effector rotation (base <- ee), from the layout's ee_rot_format
  input_ids      int32   [B, L]         prompt tokens, starting with BOS, right-padded
  attention_mask bool    [B, L]         True on real tokens
  actions        float32 [B, T, D]      normalised action chunk in [-1, 1]   (training only)
  action_mask    bool    [B, T]         False on steps padded past the episode end (training only)
  state          float32 [B, S']        only with model.state_dim > 0: normalised proprio/condition state
  has_points     bool    [B]            (training only) False on rows without depth (an RGB-only
                                        dataset, or the 2D baseline), which then train in vl_only mode

Model input (`transforms.model_inputs(batch, config)`): the seven geometry fields become
  points         float32 [B, P, P, 3]   point map in the end-effector frame (metres), finite everywhere
  point_valid    bool    [B, P, P]      validity of each point (False = no geometry there)
and the other keys pass through.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from geovla_jax.shared.errors import BatchError  # noqa: F401  (re-exported)


def _shared(config, batch_size: int, with_actions: bool) -> dict:
    m = config.model
    img, length = m.vlm.image_size, m.vlm.max_text_len
    spec = {"image": ((batch_size, img, img, 3), np.uint8),
            "input_ids": ((batch_size, length), np.int32),
            "attention_mask": ((batch_size, length), np.bool_)}
    if with_actions:
        spec["actions"] = ((batch_size, m.chunk, m.action_dim), np.float32)
        spec["action_mask"] = ((batch_size, m.chunk), np.bool_)
        spec["has_points"] = ((batch_size,), np.bool_)
    if m.state_dim:
        spec["state"] = ((batch_size, m.state_dim), np.float32)
    return spec


def expected_shapes(config, batch_size: int, with_actions: bool = True) -> dict:
    """{key: (shape, dtype)} of the batch form for `config` (a configs/libero.py ConfigDict)."""
    p = config.model.pen.map_size
    f32 = np.float32
    geometry = {"depth": ((batch_size, p, p), f32), "pixel_u": ((batch_size, p), f32),
                "pixel_v": ((batch_size, p), f32), "intrinsics": ((batch_size, 3, 3), f32),
                "extrinsics": ((batch_size, 4, 4), f32), "ee_pos": ((batch_size, 3), f32),
                "ee_rot": ((batch_size, 3, 3), f32)}
    return {**_shared(config, batch_size, with_actions), **geometry}


def model_input_shapes(config, batch_size: int) -> dict:
    """{key: (shape, dtype)} of the model's input at inference (after `transforms.model_inputs`)."""
    p = config.model.pen.map_size
    return {**_shared(config, batch_size, False), "points": ((batch_size, p, p, 3), np.float32),
            "point_valid": ((batch_size, p, p), np.bool_)}


def _dtype(value) -> np.dtype:
    return np.dtype(getattr(value, "dtype", np.asarray(value).dtype))


def check_batch(batch: Mapping, config, with_actions: bool = True, rows: int | None = None) -> None:
    """Raise BatchError naming the first missing key, or the key whose shape/dtype is wrong.

    rows: the batch size the caller needs (the trainer: this process's share of train.global_batch);
    None takes it from `image`."""
    if not isinstance(batch, Mapping):
        raise BatchError(f"batch must be a dict of arrays, got {type(batch).__name__}")
    first = batch.get("image")
    if first is None:
        raise BatchError(f"batch is missing 'image'; it has {sorted(batch)}")
    bsz = (np.shape(first)[0] if np.ndim(first) else 0) if rows is None else rows
    spec = expected_shapes(config, bsz, with_actions)
    for key, (shape, dtype) in spec.items():
        if key not in batch:
            raise BatchError(f"batch is missing {key!r}; it has {sorted(batch)}")
        got = tuple(np.shape(batch[key]))
        if got != shape:
            raise BatchError(f"batch[{key!r}] has shape {got}, expected {shape}")
        if np.dtype(dtype).kind != _dtype(batch[key]).kind:
            raise BatchError(f"batch[{key!r}] has dtype {_dtype(batch[key])}, expected {np.dtype(dtype)}")

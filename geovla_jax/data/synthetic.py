"""Synthetic batches of the batch form (geovla_jax/shared/batch.py), for tests and GPU benchmarks.

The accelerator machine has no TensorFlow, so benchmarks there draw from this source. Each row is a
tilted plane (with holes) in front of a camera, and the end-effector at a random offset from its
nominal place before it; the actions are a deterministic function of that offset, which the point map
shows, and of the instruction, so that a model can learn them: a falling loss on synthetic data means
the conditioning paths carry information. Model-level code that skips the train step takes
`transforms.model_inputs(synthetic_batch(...), config)`.
"""

from __future__ import annotations

import numpy as np

from geovla_jax.shared import transforms

SAMPLER = "synthetic/seed-step/v2"     # batch of step s = synthetic_batch(seed=(seed, *stream, s))
PLANE_DEPTH = 0.6                      # metres from the camera to the plane along the optical axis


def synthetic_batch(config, batch_size: int, seed: int = 0, with_actions: bool = True) -> dict:
    """One batch of numpy arrays matching `batch.expected_shapes(config, batch_size)`."""
    rng = np.random.default_rng(seed)
    m = config.model
    b, p, size = batch_size, m.pen.map_size, m.vlm.image_size
    image = rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)
    # Camera at the base origin looking along +z, focal p: the P x P depth grid sees +-0.3 m at 0.6 m.
    k = np.array([[p, 0, (p - 1) / 2], [0, p, (p - 1) / 2], [0, 0, 1]], np.float32)
    slope = (np.arange(p) - (p - 1) / 2) / p
    plane = PLANE_DEPTH / (1 + 0.1 * slope)                      # the plane 0.1 x + z = 0.6, per column
    depth = np.where(rng.random((b, p, p)) > 0.1, plane[None, None, :], 0.0).astype(np.float32)   # 0 = hole
    offset = rng.uniform(-0.2, 0.2, (b, 3)).astype(np.float32)
    ee_pos = np.array([0.0, 0.0, PLANE_DEPTH / 2], np.float32) + offset
    eye = lambda n: np.broadcast_to(np.eye(n, dtype=np.float32), (b, n, n))  # noqa: E731
    out = transforms.raw_inputs(config, image, depth, np.broadcast_to(k, (b, 3, 3)), eye(4), ee_pos, eye(3), xp=np)
    length = m.vlm.max_text_len
    vocab = m.vlm.llm.vocab_size
    ids = rng.integers(3, min(vocab, 259), (b, length)).astype(np.int32)
    ids[:, 0] = 1  # BOS
    lengths = rng.integers(max(2, length // 2), length + 1, b)
    mask = np.arange(length)[None] < lengths[:, None]
    ids = np.where(mask, ids, m.vlm.llm.pad_id).astype(np.int32)
    out["input_ids"], out["attention_mask"] = ids, mask
    if m.state_dim:
        out["state"] = rng.normal(size=(b, m.state_dim)).astype(np.float32)
    if with_actions:
        t, a = m.chunk, m.action_dim
        steps = np.linspace(1.0, 0.2, t, dtype=np.float32)[None, :, None]
        trans = np.clip(-offset[:, None, :] * 4 * steps, -1, 1)      # back to the nominal place
        rot = np.zeros((b, t, a - 4), np.float32)
        grip = np.where(ids[:, 1:2] % 2 == 0, 1.0, -1.0)[:, None, :].repeat(t, 1).astype(np.float32)
        out["actions"] = np.concatenate([trans, rot, grip], axis=-1).astype(np.float32)
        out["action_mask"] = np.ones((b, t), np.bool_)
        out["has_points"] = np.ones((b,), np.bool_)
    return out


def synthetic_batches(config, batch_size: int, seed: int = 0, start_step: int = 0, stream: tuple = ()):
    """Endless iterator of the synthetic batches of steps start_step, start_step + 1, ... (a pure
    function of (seed, step), so a resumed run draws what an uninterrupted one would)."""
    step = start_step
    while True:
        yield synthetic_batch(config, batch_size, seed=(seed, *stream, step))
        step += 1


def synthetic_statistics(config) -> dict:
    """Statistics under which synthetic actions are already normalised ([-1, 1], gripper ±1)."""
    dim = config.model.action_dim
    ones = [1.0] * dim
    entry = {"action": {"q01": [-1.0] * dim, "q99": ones, "mean": [0.0] * dim, "std": ones},
             "gripper": {"open": -1.0, "close": 1.0}, "num_frames": 0}
    return {"synthetic": entry}

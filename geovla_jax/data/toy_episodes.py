"""Toy geovla-RLDS episodes (tests, loader benchmark) whose every value encodes where it came from.

action[t] = (100 * episode + t, t, 0, 0, 0, 0, gripper) so a chunk's contents name their frame; the
image's red channel is the episode index and green the step, so a batch row names its source frame.
"""

from __future__ import annotations

import numpy as np

SIZE = 16          # image and depth resolution of the test datasets
FOCAL = 20.0


def intrinsics(size: int = SIZE, focal: float = FOCAL) -> np.ndarray:
    return np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]], np.float32)


def camera_looking_down(height: float = 1.0) -> np.ndarray:
    """Camera-to-base [4,4]: camera at (0, 0, height) looking straight down (-z in the base)."""
    ext = np.eye(4, dtype=np.float32)
    ext[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], np.float32)  # x right, y down, z forward
    ext[2, 3] = height
    return ext


def make_episode(index: int, length: int, *, size: int = SIZE, instruction: str | None = None) -> dict:
    t = np.arange(length, dtype=np.float32)
    action = np.zeros((length, 7), np.float32)
    action[:, 0] = 100 * index + t
    action[:, 1] = t
    action[:, 6] = np.where(t % 4 < 2, 1.0, -1.0)
    image = np.zeros((length, size, size, 3), np.uint8)
    image[..., 0] = index
    image[..., 1] = np.arange(length, dtype=np.uint8)[:, None, None]
    depth = np.full((length, size, size), 0.8, np.float32)
    state = np.zeros((length, 8), np.float32)
    state[:, 0] = 0.01 * t           # the end-effector moves along x
    state[:, 2] = 0.2
    state[:, 6:] = 0.04
    return {
        "steps": {
            "observation": {
                "image": image, "depth": depth,
                "camera_intrinsics": np.tile(intrinsics(size), (length, 1, 1)),
                "camera_extrinsics": np.tile(camera_looking_down(), (length, 1, 1)),
                "state": state,
            },
            "action": action,
            "language_instruction": instruction or f"Pick up object {index}",
        },
        "episode_metadata": {"task_id": index, "init_id": 0, "suite": "test", "success": True},
    }

"""Our action and state conventions on the simulated Panda, in JAX: the same maps as `libero/frames.py`
(numpy only, for LIBERO's venv), traced inside the jitted step.

Our action (docs/architecture.md §6): base-frame position deltas in units of 0.05 m and increments of the
state's Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)) in units of 0.5 rad. The Panda scenes take it and
turn it into LIBERO's OSC_POSE action (world-frame axis-angle, what osc.py runs) exactly as the LIBERO
bridge does for a policy on LIBERO itself, so a demo or a policy moves our Panda and LIBERO's the same.
Our scenes' robot base is axis-aligned with the scene frame (LIBERO's has zero yaw), so base and world
rotations coincide and only positions shift by the base position.
"""

from __future__ import annotations

import jax.numpy as jnp

from geovla_jax.shared import transforms

POSITION_SCALE = 0.05
ROTATION_SCALE = 0.5


def euler_xyz(rot):
    """R [3, 3] -> (roll, pitch, yaw), pitch in [-pi/2, pi/2]."""
    pitch = jnp.arctan2(-rot[2, 0], jnp.hypot(rot[0, 0], rot[1, 0]))
    return jnp.stack([jnp.arctan2(rot[2, 1], rot[2, 2]), pitch, jnp.arctan2(rot[1, 0], rot[0, 0])])


def euler_matrix(rpy):
    return transforms.rotation_matrix(rpy, "euler_xyz", jnp)


def axis_angle(rot):
    """R [3, 3] of angle < pi -> its rotation vector (the deltas here stay far below pi)."""
    skew = 0.5 * jnp.stack([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    s = jnp.linalg.norm(skew)                          # sin(angle)
    c = 0.5 * (jnp.trace(rot) - 1.0)                   # cos(angle)
    angle = jnp.arctan2(s, c)
    scale = jnp.where(s > 1e-7, angle / jnp.maximum(s, 1e-7), 1.0)
    return skew * scale


def libero_action(action, ee_rot):
    """Our action [7] at the end effector's rotation ee_rot [3, 3] -> LIBERO's OSC_POSE action [7] (the
    rotation part is unclipped here; osc.set_goal clips to [-1, 1] as robosuite does)."""
    a = jnp.clip(action, -1.0, 1.0)
    goal = euler_matrix(euler_xyz(ee_rot) + a[3:6] * ROTATION_SCALE)
    delta = goal @ ee_rot.T
    grip = jnp.where(a[6] > 0, 1.0, -1.0)
    return jnp.concatenate([a[:3], axis_angle(delta) / ROTATION_SCALE, grip[None]])

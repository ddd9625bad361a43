"""The one mapping between LIBERO's robosuite embodiment and this project's conventions: actions, the state
vector, the base and camera frames, depth and image orientation. numpy only (it runs in LIBERO's venv).

Ours (geovla_jax/data/rlds_writer.py, docs/architecture.md §6):
  action [7]  (dx, dy, dz) in the robot base frame in units of 0.05 m, (droll, dpitch, dyaw) increments of
              the state's Euler angles in units of 0.5 rad, gripper > 0 close / <= 0 open; each in [-1, 1]
  state  [8]  end-effector position in the base frame, its rotation R_base<-ee as Euler xyz
              (R = Rz(yaw) Ry(pitch) Rx(roll)), then the two finger openings (both >= 0, metres)
  camera      K with pixel centres at integer (u, v) = (col, row); extrinsics camera -> base, OpenCV
              axes (x right, y down, z forward); depth in metres along the optical axis; image row 0 = top
LIBERO's (robosuite 1.4 OSC_POSE, control_delta, fixed impedance, no interpolator):
  action [7]  clipped to [-1, 1] then scaled by 0.05 m / 0.5 rad: the goal position is the grip site's
              world position plus the world-frame delta, the goal orientation is exp(axis-angle) @ the grip
              site's world rotation (left-multiplied, so a world-frame rotation); gripper: only the sign
              counts, +1 close, -1 open
  EE frame    the controller acts on the gripper's `grip_site` (robot.eef_site_id); observation
              `robot0_eef_quat` is the hand *body*, 90 degrees about z from it, so it is not used here
  camera      MuJoCo camera axes (x right, y up, looking along -z); depth a z-buffer in [0, 1]; images
              stored upside down when robosuite.macros.IMAGE_CONVENTION == "opengl" (its default)

The exact maps need the current end-effector rotation (Euler increments are not a fixed linear map of a
world rotation); with LIBERO's base at zero yaw and the gripper pointing down they are close to identity.
"""

from __future__ import annotations

import numpy as np

POSITION_SCALE = 0.05      # m per unit action (OSC_POSE output_max[:3])
ROTATION_SCALE = 0.5       # rad per unit action (OSC_POSE output_max[3:])
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])   # camera axes: MuJoCo (y up, -z forward) -> OpenCV


class FrameError(ValueError):
    """An array handed to the mapping has the wrong shape; the message names it."""


def _check(name: str, value, tail: tuple) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.ndim < len(tail) or arr.shape[arr.ndim - len(tail):] != tail:
        raise FrameError(f"{name} must have shape [..., {', '.join(map(str, tail))}], got {arr.shape}")
    return arr


# ---------------------------------------------------------------- rotations (float64, [..., 3, 3])

def euler_xyz_to_matrix(rpy) -> np.ndarray:
    """(roll, pitch, yaw) [..., 3] -> R = Rz(yaw) Ry(pitch) Rx(roll) [..., 3, 3] (transforms.rotation_matrix's
    'euler_xyz', in float64)."""
    rpy = _check("rpy", rpy, (3,))
    (cr, cp, cy), (sr, sp, sy) = np.moveaxis(np.cos(rpy), -1, 0), np.moveaxis(np.sin(rpy), -1, 0)
    rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def matrix_to_euler_xyz(rot) -> np.ndarray:
    """Inverse of euler_xyz_to_matrix: pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi]."""
    rot = _check("rotation", rot, (3, 3))
    pitch = np.arctan2(-rot[..., 2, 0], np.hypot(rot[..., 0, 0], rot[..., 1, 0]))
    return np.stack([np.arctan2(rot[..., 2, 1], rot[..., 2, 2]), pitch,
                     np.arctan2(rot[..., 1, 0], rot[..., 0, 0])], -1)


def axis_angle_to_matrix(vec) -> np.ndarray:
    """Rotation vector [..., 3] (axis times angle) -> [..., 3, 3] (Rodrigues)."""
    vec = _check("axis-angle", vec, (3,))
    theta = np.linalg.norm(vec, axis=-1)[..., None, None]
    k = np.zeros(vec.shape[:-1] + (3, 3))
    x, y, z = np.moveaxis(vec, -1, 0)
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -z, y, -x
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = z, -y, x
    small = theta < 1e-9      # sin(t)/t -> 1, (1 - cos t)/t^2 -> 1/2
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def matrix_to_axis_angle(rot) -> np.ndarray:
    """Rotation [..., 3, 3] -> rotation vector [..., 3] with angle in [0, pi], through the unit quaternion
    (Shepperd's largest-pivot rule: stable for every angle, pi included)."""
    rot = _check("rotation", rot, (3, 3))
    m = rot
    tr = np.trace(m, axis1=-2, axis2=-1)
    pivots = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(pivots, -1)
    q = np.empty(rot.shape[:-2] + (4,))           # w, x, y, z
    for i in range(4):
        sel = best == i
        if not sel.any():
            continue
        mi = m[sel]
        if i == 0:
            s = 2 * np.sqrt(1 + tr[sel])
            qi = [s / 4, (mi[:, 2, 1] - mi[:, 1, 2]) / s, (mi[:, 0, 2] - mi[:, 2, 0]) / s, (mi[:, 1, 0] - mi[:, 0, 1]) / s]
        else:
            a, b, c = (i - 1, i % 3, (i + 1) % 3)
            s = 2 * np.sqrt(1 + 2 * mi[:, a, a] - tr[sel])
            qi = [None] * 4
            qi[0] = (mi[:, c, b] - mi[:, b, c]) / s
            qi[1 + a] = s / 4
            qi[1 + b] = (mi[:, b, a] + mi[:, a, b]) / s
            qi[1 + c] = (mi[:, c, a] + mi[:, a, c]) / s
        q[sel] = np.stack(qi, -1)
    q = np.where(q[..., :1] < 0, -q, q)           # w >= 0: angle in [0, pi]
    vnorm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(vnorm, q[..., :1])
    scale = np.where(vnorm > 1e-12, angle / np.maximum(vnorm, 1e-300), 2.0)   # small angles: 2 v
    return q[..., 1:] * scale


def wrap_angle(x) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (np.asarray(x, np.float64) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- the base frame and the state vector

def pose_in_base(base_pos, base_rot, pos_world, rot_world):
    """A world pose (pos [..., 3], rot [..., 3, 3]) expressed in the robot base frame (base_pos [3],
    base_rot [3, 3] = R_world<-base)."""
    base_pos, base_rot = _check("base_pos", base_pos, (3,)), _check("base_rot", base_rot, (3, 3))
    pos = _check("pos_world", pos_world, (3,))
    rot = _check("rot_world", rot_world, (3, 3))
    return np.einsum("ji,...j->...i", base_rot, pos - base_pos), np.einsum("ji,...jk->...ik", base_rot, rot)


def ee_state(base_pos, base_rot, site_pos, site_rot, gripper_qpos) -> np.ndarray:
    """Our state [..., 8] from the grip site's world pose and robosuite's `robot0_gripper_qpos` [..., 2]
    (Panda: left finger +, right finger -; ours: both openings >= 0)."""
    pos, rot = pose_in_base(base_pos, base_rot, site_pos, site_rot)
    fingers = _check("gripper_qpos", gripper_qpos, (2,)) * np.array([1.0, -1.0])
    return np.concatenate([pos, matrix_to_euler_xyz(rot), fingers], -1).astype(np.float32)


# ---------------------------------------------------------------- actions

def libero_action(action, ee_rot_base, base_rot) -> np.ndarray:
    """Our action [..., 7] at end-effector rotation ee_rot_base [..., 3, 3] (R_base<-ee, the state's)
    -> LIBERO's OSC_POSE action [..., 7]. Ours is clipped to [-1, 1] first (our simulator's box); the
    result is exact wherever it lies in [-1, 1], which robosuite clips to."""
    a = np.clip(_check("action", action, (7,)), -1.0, 1.0)
    cur = _check("ee_rot_base", ee_rot_base, (3, 3))
    base_rot = _check("base_rot", base_rot, (3, 3))
    d_pos = np.einsum("ij,...j->...i", base_rot, a[..., :3] * POSITION_SCALE)
    goal = euler_xyz_to_matrix(matrix_to_euler_xyz(cur) + a[..., 3:6] * ROTATION_SCALE)
    delta_base = goal @ np.swapaxes(cur, -1, -2)                    # R_goal = delta @ R_current, base frame
    delta_world = base_rot @ delta_base @ base_rot.T
    grip = np.where(a[..., 6:] > 0, 1.0, -1.0)
    return np.concatenate([d_pos / POSITION_SCALE, matrix_to_axis_angle(delta_world) / ROTATION_SCALE, grip],
                          -1).astype(np.float32)


def our_action(action, ee_rot_base, base_rot) -> np.ndarray:
    """LIBERO's OSC_POSE action [..., 7] (clipped to [-1, 1] as robosuite does) at end-effector rotation
    ee_rot_base [..., 3, 3] -> our action [..., 7]: the same goal pose, as base-frame position and Euler
    increments. Gripper: > 0 close -> +1, else -1 (robosuite's 0 'hold' has no counterpart in ours)."""
    a = np.clip(_check("action", action, (7,)), -1.0, 1.0)
    cur = _check("ee_rot_base", ee_rot_base, (3, 3))
    base_rot = _check("base_rot", base_rot, (3, 3))
    d_pos = np.einsum("ji,...j->...i", base_rot, a[..., :3] * POSITION_SCALE)
    delta_world = axis_angle_to_matrix(a[..., 3:6] * ROTATION_SCALE)
    goal = base_rot.T @ delta_world @ base_rot @ cur
    d_rpy = wrap_angle(matrix_to_euler_xyz(goal) - matrix_to_euler_xyz(cur))
    grip = np.where(a[..., 6:] > 0, 1.0, -1.0)
    return np.concatenate([d_pos / POSITION_SCALE, d_rpy / ROTATION_SCALE, grip], -1).astype(np.float32)


# ---------------------------------------------------------------- cameras, depth, images

def camera_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """K [3, 3] of a MuJoCo camera (vertical field of view, square pixels), principal point at the image
    centre in our integer-pixel-centre convention ((W - 1) / 2, (H - 1) / 2)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], np.float32)


def camera_extrinsics(cam_pos, cam_rot, base_pos, base_rot) -> np.ndarray:
    """Camera -> base [4, 4] with OpenCV axes, from MuJoCo's cam_xpos [3] / cam_xmat [3, 3] (world frame)."""
    pos, rot = pose_in_base(base_pos, base_rot, cam_pos, _check("cam_rot", cam_rot, (3, 3)) @ MUJOCO_TO_OPENCV)
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rot, pos, 1.0
    return out.astype(np.float32)


def depth_metres(zbuffer, znear: float, zfar: float, extent: float) -> np.ndarray:
    """MuJoCo's z-buffer depth in [0, 1] -> metres along the optical axis: near / (1 - d (1 - near / far)),
    near / far = model.vis.map.znear / zfar times model.stat.extent. A trailing channel axis is dropped."""
    d = np.asarray(zbuffer, np.float64)
    if d.ndim >= 1 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.size and (np.nanmin(d) < 0 or np.nanmax(d) > 1):
        raise FrameError(f"z-buffer depth must lie in [0, 1], got [{np.nanmin(d)}, {np.nanmax(d)}]")
    near, far = znear * extent, zfar * extent
    return (near / (1.0 - d * (1.0 - near / far))).astype(np.float32)


def upright(image, convention: str, row_axis: int = -3):
    """A camera array read from MuJoCo (RGB [..., H, W, 3]; depth [..., H, W] with row_axis=-2) -> row 0 at
    the top. 'opengl' (what MuJoCo's renderer reads back, and robosuite's default observation convention)
    holds the bottom row first, so rows flip (only rows: columns already run left to right); 'opencv'
    is already upright."""
    if convention == "opengl":
        return np.ascontiguousarray(np.flip(np.asarray(image), axis=row_axis))
    if convention == "opencv":
        return np.asarray(image)
    raise FrameError(f"image convention must be 'opengl' or 'opencv' (robosuite.macros.IMAGE_CONVENTION), "
                     f"got {convention!r}")

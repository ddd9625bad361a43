"""Depth maps to point maps in the end-effector frame (the input of the Point Embedding Network).

Conventions (DESIGN §5): camera frame is OpenCV's (x right, y down, z forward); pixel (row i, col j)
has (u, v) = (j, i); `cam_to_base` maps camera coordinates to the robot base; points are expressed
relative to the end-effector so that the end-effector sits at the origin, which is what makes the
PEN's anchor token "the token nearest the origin".
"""

from __future__ import annotations

import jax.numpy as jnp

DEFAULT_FAR_CLIP = 3.0  # metres; depth beyond this is treated as no return


def pixel_grid(height: int, width: int, dtype=jnp.float32):
    """(u, v) coordinates of every pixel, each [H, W]: u = column, v = row."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    return u, v


def depth_to_camera(depth, intrinsics):
    """Back-project depth [..,H,W] with K [..,3,3] to camera-frame points [..,H,W,3]."""
    u, v = pixel_grid(depth.shape[-2], depth.shape[-1], depth.dtype)
    fx = intrinsics[..., 0, 0][..., None, None]
    fy = intrinsics[..., 1, 1][..., None, None]
    cx = intrinsics[..., 0, 2][..., None, None]
    cy = intrinsics[..., 1, 2][..., None, None]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return jnp.stack([x, y, depth], axis=-1)


def transform_points(points, transform):
    """Apply a homogeneous transform [..,4,4] to points [..,H,W,3]."""
    rot = transform[..., None, None, :3, :3]
    trans = transform[..., None, None, :3, 3]
    return jnp.einsum("...ij,...j->...i", rot, points) + trans


def depth_to_points(depth, intrinsics, cam_to_base, ee_pos, ee_rot=None, *,
                    frame: str = "ee_translation", far_clip: float = DEFAULT_FAR_CLIP):
    """Point map relative to the end-effector and its validity mask.

    Args:
      depth: [..,H,W] metres along the optical axis (NaN/inf/<=0 allowed: they become invalid).
      intrinsics: [..,3,3] camera matrix K.
      cam_to_base: [..,4,4] camera-to-base transform.
      ee_pos: [..,3] end-effector position in the base frame.
      ee_rot: [..,3,3] end-effector orientation (base <- ee); needed for frame='ee_pose'.
      frame: 'ee_translation' (shift only, as the authors' code) or 'ee_pose' (also rotate into the
        end-effector's axes).
      far_clip: depth at or beyond this is invalid.
    Returns:
      points [..,H,W,3] float (0 where invalid, never NaN), valid [..,H,W] bool.
    """
    if frame not in ("ee_translation", "ee_pose"):
        raise ValueError(f"geometry.depth_to_points: frame must be 'ee_translation' or 'ee_pose', got {frame!r}")
    depth = jnp.asarray(depth)
    dtype = depth.dtype if jnp.issubdtype(depth.dtype, jnp.floating) else jnp.float32
    depth = depth.astype(dtype)
    valid = jnp.isfinite(depth) & (depth > 0) & (depth < far_clip)
    safe_depth = jnp.where(valid, depth, 0.0)
    cam = depth_to_camera(safe_depth, jnp.asarray(intrinsics, dtype))
    base = transform_points(cam, jnp.asarray(cam_to_base, dtype))
    rel = base - jnp.asarray(ee_pos, dtype)[..., None, None, :]
    if frame == "ee_pose":
        if ee_rot is None:
            raise ValueError("geometry.depth_to_points: frame='ee_pose' needs ee_rot [..,3,3]")
        rot = jnp.asarray(ee_rot, dtype)[..., None, None, :, :]
        rel = jnp.einsum("...ji,...j->...i", rot, rel)  # R^T (p - t)
    points = jnp.where(valid[..., None], rel, 0.0)
    return points, valid


def crop_workspace(points, valid, lower, upper):
    """Invalidate points outside the axis-aligned box [lower, upper] (a separate step by design)."""
    lower = jnp.asarray(lower, points.dtype)
    upper = jnp.asarray(upper, points.dtype)
    inside = jnp.all((points >= lower) & (points <= upper), axis=-1)
    valid = valid & inside
    return jnp.where(valid[..., None], points, 0.0), valid


def project_points(points_base, intrinsics, cam_to_base):
    """Inverse of back-projection: base-frame points [..,N,3] -> (u, v, z) [..,N,3] in the camera."""
    base_to_cam = jnp.linalg.inv(cam_to_base)
    cam = jnp.einsum("...ij,...nj->...ni", base_to_cam[..., :3, :3], points_base) + base_to_cam[..., None, :3, 3]
    z = cam[..., 2]
    u = intrinsics[..., None, 0, 0] * cam[..., 0] / z + intrinsics[..., None, 0, 2]
    v = intrinsics[..., None, 1, 1] * cam[..., 1] / z + intrinsics[..., None, 1, 2]
    return jnp.stack([u, v, z], axis=-1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Camera-to-base transform [4,4] for an OpenCV camera at `eye` looking at `target`."""
    eye = jnp.asarray(eye, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    up = jnp.asarray(up, jnp.float32)
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)  # y points down in the image
    rot = jnp.stack([x, y, z], axis=-1)
    out = jnp.eye(4, dtype=jnp.float32)
    return out.at[:3, :3].set(rot).at[:3, 3].set(eye)


def intrinsics_from_fov(width: int, height: int, fovy_deg: float):
    """Pinhole K [3,3] for a vertical field of view (MuJoCo cameras are specified this way)."""
    f = 0.5 * height / jnp.tan(jnp.deg2rad(fovy_deg) / 2)
    return jnp.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], jnp.float32)


def rotation_matrix(angles, fmt: str):
    """[..., 3] euler (roll, pitch, yaw; R = Rz Ry Rx) or axis-angle -> [..., 3, 3] (base <- ee), jnp."""
    angles = jnp.asarray(angles, jnp.float32)
    if fmt == "euler_xyz":
        c, s = jnp.cos(angles), jnp.sin(angles)
        cr, cp, cy = c[..., 0], c[..., 1], c[..., 2]
        sr, sp, sy = s[..., 0], s[..., 1], s[..., 2]
        rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr]]
        return jnp.stack([jnp.stack(r, -1) for r in rows], -2)
    if fmt == "axis_angle":
        theta = jnp.linalg.norm(angles, axis=-1, keepdims=True)
        x, y, z = jnp.moveaxis(angles / jnp.maximum(theta, 1e-12), -1, 0)
        zero = jnp.zeros_like(x)
        k = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                       jnp.stack([-y, x, zero], -1)], -2)
        th = theta[..., None]
        return jnp.eye(3) + jnp.sin(th) * k + (1 - jnp.cos(th)) * (k @ k)
    raise ValueError(f"ee_rot_format must be 'euler_xyz' or 'axis_angle', got {fmt!r}")

"""Camera geometry: pinhole intrinsics, look-at extrinsics, projection, and the full-resolution point map.

Conventions (docs/architecture.md §6) and the one point-map definition: geovla_jax/shared/transforms.py.
"""

from __future__ import annotations

import jax.numpy as jnp

from geovla_jax.shared import transforms

DEFAULT_FAR_CLIP = 3.0  # metres; depth beyond this is treated as no return


def pixel_grid(height: int, width: int, dtype=jnp.float32):
    """(u, v) coordinates of every pixel, each [H, W]: u = column, v = row."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    return u, v


def depth_to_points(depth, intrinsics, cam_to_base, ee_pos, ee_rot=None, *,
                    frame: str = "ee_translation", far_clip: float = DEFAULT_FAR_CLIP):
    """Point map of every pixel of depth [..,H,W] ([..,H,W,3] and validity [..,H,W]), jnp.

    `transforms.point_map` with each pixel's own (u, v) and no workspace crop: the full-resolution
    view (camera checks, the PEN's tests); the loader and policy sample the PEN's grid first.
    """
    depth = jnp.asarray(depth, jnp.float32)
    u, v = (jnp.arange(n, dtype=jnp.float32) for n in (depth.shape[-1], depth.shape[-2]))
    return transforms.point_map(depth, u, v, intrinsics, cam_to_base, ee_pos, ee_rot, frame=frame,
                                far_clip=far_clip, xp=jnp)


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

"""Batched RGB-D camera from `mjx.ray`, in the conventions of `geovla_jax.geometry`.

Why rays: `mjx.render` needs the Warp backend (not installed); `mjx.ray` is plain JAX. Each pixel's ray
direction is R @ ((u - cx) / fx, (v - cy) / fy, 1), whose camera-z component is 1, so the ray parameter
returned by `mjx.ray` *is* the depth along the optical axis (not the ray length), exactly what
`geometry.depth_to_points` back-projects. No hit -> depth 0 (invalid).

Colour is the hit geom's per-world `geom_rgba` with Lambert shading from one fixed light plus ambient.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from geovla_jax import geometry

LIGHT_DIR = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
AMBIENT = 0.4


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """The third-person camera; `yaw_deg` rotates the eye about the vertical axis through `target`."""
    height: int = 224
    width: int = 224
    fovy_deg: float = 55.0
    eye: tuple = (0.58, 0.0, 0.6)
    target: tuple = (-0.04, 0.0, 0.0)

    def intrinsics(self):
        """K [3,3] with cx = (W-1)/2, cy = (H-1)/2, f from the vertical fov."""
        return geometry.intrinsics_from_fov(self.width, self.height, self.fovy_deg)

    def extrinsics(self, yaw_deg=0.0):
        """Camera-to-base [4,4] for the eye rotated by `yaw_deg` (traceable) about the target's z axis."""
        target = jnp.asarray(self.target, jnp.float32)
        rel = jnp.asarray(self.eye, jnp.float32) - target
        a = jnp.deg2rad(jnp.asarray(yaw_deg, jnp.float32))
        c, s = jnp.cos(a), jnp.sin(a)
        eye = target + jnp.stack([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        return geometry.look_at(eye, target)


def pixel_rays(intrinsics, cam_to_base, height: int, width: int):
    """Ray origin [3] and directions [H*W, 3] (unit camera-z, so ray distance = optical depth)."""
    u, v = geometry.pixel_grid(height, width)
    x = (u - intrinsics[0, 2]) / intrinsics[0, 0]
    y = (v - intrinsics[1, 2]) / intrinsics[1, 1]
    cam = jnp.stack([x, y, jnp.ones_like(x)], axis=-1).reshape(-1, 3)
    return cam_to_base[:3, 3], cam @ cam_to_base[:3, :3].T


def _local_normals(geom_type, size, local):
    """Outward normals [P,3] in each hit geom's frame, for plane / sphere / capsule / box hits."""
    plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)
    sphere = local
    axial = local.at[:, :2].set(0.0)
    axial = axial.at[:, 2].set(jnp.clip(local[:, 2], -size[:, 1], size[:, 1]))
    capsule = local - axial
    ratio = jnp.abs(local) / jnp.maximum(size, 1e-6)
    face = jax.nn.one_hot(jnp.argmax(ratio, axis=-1), 3) * jnp.sign(local)
    normal = jnp.select([geom_type[:, None] == 0, geom_type[:, None] == 2, geom_type[:, None] == 3],
                        [plane, sphere, capsule], face)
    return normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)


def render(m: mjx.Model, d: mjx.Data, intrinsics, cam_to_base, height: int, width: int):
    """One world's RGB uint8 [H,W,3] and depth float32 [H,W] (metres along the optical axis, 0 = no hit)."""
    origin, dirs = pixel_rays(intrinsics, cam_to_base, height, width)
    dist, gid = jax.vmap(lambda vec: mjx.ray(m, d, origin, vec))(dirs)
    hit = gid >= 0
    g = jnp.maximum(gid, 0)
    point = origin + dist[:, None] * dirs
    xmat = d.geom_xmat[g]
    local = jnp.einsum("pji,pj->pi", xmat, point - d.geom_xpos[g])
    gtype = jnp.asarray(np.asarray(m.geom_type))[g]
    normal = jnp.einsum("pij,pj->pi", xmat, _local_normals(gtype, m.geom_size[g], local))
    facing = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)
    light = AMBIENT + (1 - AMBIENT) * jnp.clip(facing @ jnp.asarray(LIGHT_DIR, facing.dtype), 0.0, 1.0)
    rgb = jnp.where(hit[:, None], m.geom_rgba[g, :3] * light[:, None], 0.0)
    image = jnp.clip(jnp.round(rgb * 255), 0, 255).astype(jnp.uint8).reshape(height, width, 3)
    depth = jnp.where(hit, dist, 0.0).astype(jnp.float32).reshape(height, width)
    return image, depth

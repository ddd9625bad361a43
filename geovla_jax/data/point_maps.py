"""Depth -> end-effector-frame point maps at the PEN's map size, in tf.data or on device.

Both paths follow `geovla_jax.geometry.depth_to_points` + `crop_workspace` (DESIGN §2/§5) and pick the
same pixels when the depth image is larger or smaller than the map: nearest-neighbour rows/cols
`floor((i + 0.5) * H / P)`, each point back-projected from its *source* pixel (u, v), so resizing never
bends geometry. Invalid points (non-finite, <= 0, beyond far clip, outside the workspace, or non-finite
after the transform; in tf a frame with non-finite camera parameters is wholly invalid) are 0
with valid False; never NaN.

Which path the trainer uses: `config.data.points_in_pipeline` (default True) puts `points`/`point_valid`
in the batch; if False the batch carries raw `depth`/`intrinsics`/`extrinsics`/`ee_pos`/`ee_rot` and the
trainer calls `points_on_device(batch, config)` (inside its jitted step) before the model.
"""

from __future__ import annotations

import numpy as np

RAW_KEYS = ("depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot")


def sample_indices(source: int, target: int) -> np.ndarray:
    """Nearest-neighbour source indices [target] for resizing `source` pixels to `target`."""
    return np.minimum(np.floor((np.arange(target) + 0.5) * source / target), source - 1).astype(np.int32)


def rotation_tf(angles, fmt: str):
    """[3] euler (roll, pitch, yaw; R = Rz Ry Rx) or axis-angle -> rotation matrix [3, 3] (base <- ee)."""
    import tensorflow as tf

    angles = tf.cast(angles, tf.float32)
    if fmt == "euler_xyz":
        cr, cp, cy = tf.unstack(tf.cos(angles))
        sr, sp, sy = tf.unstack(tf.sin(angles))
        return tf.stack([
            tf.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr]),
            tf.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr]),
            tf.stack([-sp, cp * sr, cp * cr]),
        ])
    if fmt == "axis_angle":
        theta = tf.norm(angles)
        axis = angles / tf.maximum(theta, 1e-12)
        x, y, z = tf.unstack(axis)
        zero = tf.zeros_like(x)
        k = tf.stack([tf.stack([zero, -z, y]), tf.stack([z, zero, -x]), tf.stack([-y, x, zero])])
        return tf.eye(3) + tf.sin(theta) * k + (1 - tf.cos(theta)) * (k @ k)
    raise ValueError(f"data.features.ee_rot_format must be 'euler_xyz' or 'axis_angle', got {fmt!r}")


def points_tf(depth, intrinsics, extrinsics, ee_pos, ee_rot=None, *, size: int, frame: str = "ee_translation",
              far_clip: float = 3.0, workspace_min=(-1.0,) * 3, workspace_max=(1.0,) * 3):
    """tf twin of depth_to_points + crop_workspace for one frame: depth [H, W] -> ([P,P,3], [P,P]).

    Written per coordinate plane: with a = (u - cx) / fx and b = (v - cy) / fy, the point is
    z * (R a_u + R b_v + R_z) + t, so each output plane is z times an outer sum of two vectors, which
    is several times faster in tf than stacking [P,P,3] tensors and an einsum.
    """
    import tensorflow as tf

    height, width = depth.shape
    rows, cols = sample_indices(height, size), sample_indices(width, size)
    depth = tf.cast(depth, tf.float32)
    if height != size or not (rows == np.arange(size)).all():
        depth = tf.gather(depth, rows, axis=0)
    if width != size or not (cols == np.arange(size)).all():
        depth = tf.gather(depth, cols, axis=1)
    valid = tf.math.is_finite(depth) & (depth > 0) & (depth < far_clip)
    z = tf.where(valid, depth, 0.0)
    k = tf.cast(intrinsics, tf.float32)
    a = (tf.constant(cols, tf.float32) - k[0, 2]) / k[0, 0]           # [P] per column
    b = (tf.constant(rows, tf.float32) - k[1, 2]) / k[1, 1]           # [P] per row
    ext = tf.cast(extrinsics, tf.float32)
    rot, trans = ext[:3, :3], ext[:3, 3] - tf.cast(ee_pos, tf.float32)
    if frame == "ee_pose":
        ee_t = tf.transpose(tf.cast(ee_rot, tf.float32))              # R_ee^T (R p + t - ee)
        rot, trans = ee_t @ rot, tf.linalg.matvec(ee_t, trans)
    elif frame != "ee_translation":
        raise ValueError(f"model.point_frame must be 'ee_translation' or 'ee_pose', got {frame!r}")
    # z is finite (0 where invalid), so a point is non-finite only through non-finite camera parameters:
    # checked once on the small tensors (a frame with a broken K or extrinsics is wholly invalid).
    finite = (tf.reduce_all(tf.math.is_finite(a)) & tf.reduce_all(tf.math.is_finite(b))
              & tf.reduce_all(tf.math.is_finite(rot)) & tf.reduce_all(tf.math.is_finite(trans)))
    valid = valid & finite
    planes = []
    for c in range(3):
        coeff = rot[c, 0] * a[None, :] + (rot[c, 1] * b + rot[c, 2])[:, None]
        plane = coeff * z + trans[c]
        valid = valid & (plane >= workspace_min[c]) & (plane <= workspace_max[c])
        planes.append(plane)
    return tf.where(valid[..., None], tf.stack(planes, axis=-1), 0.0), valid


def points_on_device(raw_batch: dict, config) -> dict:
    """Replace the raw depth fields of a batch by `points` [B,P,P,3] / `point_valid` [B,P,P] (jnp, jittable).

    raw_batch holds depth [B,H,W], intrinsics [B,3,3], extrinsics [B,4,4], ee_pos [B,3], ee_rot [B,3,3].
    """
    import jax.numpy as jnp

    from geovla_jax import geometry

    missing = [k for k in RAW_KEYS if k not in raw_batch]
    if missing:
        raise KeyError(f"points_on_device: batch is missing {missing}; it has {sorted(raw_batch)}")
    d = config.data
    size = config.model.pen.map_size
    depth = raw_batch["depth"]
    points, valid = geometry.depth_to_points(depth, raw_batch["intrinsics"], raw_batch["extrinsics"],
                                             raw_batch["ee_pos"], raw_batch["ee_rot"],
                                             frame=config.model.point_frame, far_clip=d.far_clip)
    rows = sample_indices(depth.shape[-2], size)
    cols = sample_indices(depth.shape[-1], size)
    points = points[:, rows][:, :, cols]
    valid = valid[:, rows][:, :, cols] & jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(valid[..., None], points, 0.0)
    points, valid = geometry.crop_workspace(points, valid, d.workspace_min, d.workspace_max)
    out = {k: v for k, v in raw_batch.items() if k not in RAW_KEYS}
    out["points"], out["point_valid"] = points, valid
    return out

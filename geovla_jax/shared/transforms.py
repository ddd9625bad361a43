"""Raw observation -> model input, each transform defined once for the loader, the train step and the policy.

Every function here is written against an array namespace `xp`: numpy on the host (in-memory episodes,
tests), jax.numpy inside the jitted train step and `GeoVLAPolicy.act`, tensorflow.experimental.numpy
inside tf.data (found from the arrays, or passed). So tf.data, the in-memory source and the policy run
the same source instead of copies held together by parity tests (openpi's one transform list shared by
loader and policy). What depends only on sizes (resize taps, the pixels a depth map is sampled at) is
numpy computed from static shapes, once per size.

A frame's path (docs/architecture.md §2), with where each step runs:
  decode_depth   stored depth -> metres                                          loader
  action_chunk   T-step chunk indices and pad mask from each step                 loader (per episode)
  raw_inputs     image resized to the VLM's size; depth sampled at the PEN's P x P loader, policy
                 grid with the source pixel coordinates of its columns and rows;
                 the end-effector rotation as a matrix
  model_inputs   the batch form (shared/batch.py) -> points / point_valid (`point_map`)  train step, policy
Normalisation of actions and state is data/normalization.py (numpy or jax.numpy, after batching).

Conventions: OpenCV camera frame (x right, y down, z forward); pixel (row i, col j) has (u, v) = (j, i);
extrinsics map camera to robot base; points are relative to the end-effector, which so sits at the
origin (what makes the PEN's anchor "the token nearest the origin").
"""

from __future__ import annotations

import functools

import numpy as np

ROTATION_FORMATS = ("euler_xyz", "axis_angle", "matrix")
POINT_FRAMES = ("ee_translation", "ee_pose")
GEOMETRY_KEYS = ("depth", "pixel_u", "pixel_v", "intrinsics", "extrinsics", "ee_pos", "ee_rot")


def namespace(*arrays):
    """The array namespace of the first array that is not numpy: jax.numpy, tensorflow.experimental.numpy,
    else numpy (imports are lazy: TensorFlow is never imported for numpy or jax arrays)."""
    for a in arrays:
        module = type(a).__module__
        if module.startswith("tensorflow"):
            import tensorflow.experimental.numpy as tnp

            return tnp
        if module.startswith(("jax", "jaxlib")):
            import jax.numpy as jnp

            return jnp
    return np


def _f32(xp, x):
    return xp.asarray(x, dtype=xp.float32)


# ---------------------------------------------------------------- rotation

def rotation_matrix(rot, fmt: str, xp=None):
    """End-effector orientation -> rotation matrix [..., 3, 3] (base <- ee), float32.

    fmt: 'euler_xyz' ([..., 3] roll, pitch, yaw; R = Rz Ry Rx), 'axis_angle' ([..., 3], the angle is
    the norm), or 'matrix' ([..., 3, 3], passed through).
    """
    xp = xp or namespace(rot)
    rot = _f32(xp, rot)
    if fmt == "matrix":
        return rot
    if fmt == "euler_xyz":
        c, s = xp.cos(rot), xp.sin(rot)
        cr, cp, cy = c[..., 0], c[..., 1], c[..., 2]
        sr, sp, sy = s[..., 0], s[..., 1], s[..., 2]
        rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr]]
    elif fmt == "axis_angle":   # Rodrigues: I + sin(theta) K + (1 - cos(theta)) K^2, K the axis' cross matrix
        theta = xp.sqrt(xp.sum(rot * rot, axis=-1, keepdims=True))
        axis = rot / xp.maximum(theta, 1e-12)
        x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
        zero = xp.zeros_like(x)
        k = xp.stack([xp.stack(r, axis=-1) for r in [[zero, -z, y], [z, zero, -x], [-y, x, zero]]], axis=-2)
        th = theta[..., None]
        return xp.eye(3, dtype=xp.float32) + xp.sin(th) * k + (1 - xp.cos(th)) * xp.matmul(k, k)
    else:
        raise ValueError(f"ee_rot_format must be one of {ROTATION_FORMATS} ('matrix' for [..., 3, 3] input), "
                         f"got {fmt!r}")
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


# ---------------------------------------------------------------- depth

def decode_depth(depth, scale: float, *, batched: bool, xp=None):
    """Stored depth ([H, W] or [H, W, 1] per frame, a leading axis if `batched`; any number type) ->
    metres, float32 [(B,) H, W]. scale: `data.depth_scale` (e.g. 0.001 for millimetres)."""
    xp = xp or namespace(depth)
    depth = _f32(xp, depth) * scale
    return depth[..., 0] if depth.ndim == 3 + batched else depth


def sample_indices(source: int, target: int) -> np.ndarray:
    """Nearest source pixel [target] of each of `target` pixels over `source` ones: floor((i + 0.5) * s / t)."""
    return np.minimum(np.floor((np.arange(target) + 0.5) * source / target), source - 1).astype(np.int32)


def sample_depth(depth, size: int, xp=None):
    """Depth [.., H, W] -> (depth at a size x size grid [.., P, P], pixel_u [.., P], pixel_v [.., P]).

    Nearest pixels (`sample_indices`), never interpolated: an interpolated depth across an object's
    edge is a point on neither surface. pixel_u / pixel_v are the source columns / rows the grid took
    (float32), so the point map back-projects each sample from its own source pixel.
    """
    xp = xp or namespace(depth)
    height, width = int(depth.shape[-2]), int(depth.shape[-1])
    rows, cols = sample_indices(height, size), sample_indices(width, size)
    depth = _f32(xp, depth)
    if height != size or not np.array_equal(rows, np.arange(size)):
        depth = xp.take(depth, rows, axis=-2)
    if width != size or not np.array_equal(cols, np.arange(size)):
        depth = xp.take(depth, cols, axis=-1)
    lead = tuple(depth.shape[:-2])
    return (depth, xp.broadcast_to(_f32(xp, cols), lead + (size,)),
            xp.broadcast_to(_f32(xp, rows), lead + (size,)))


# ---------------------------------------------------------------- image

@functools.lru_cache(maxsize=64)
def resize_taps(source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Antialiased bilinear resampling of one axis from `source` to `target` pixels, as taps: source
    indices [target, K] (int32) and weights [target, K] (float32, each row sums to 1).

    Output pixel j samples the source at c = (j + 0.5) * source / target - 0.5 with the triangle
    kernel max(0, 1 - |c - i| / k), k = max(source / target, 1): widened when shrinking (antialiasing),
    plain bilinear when growing; the kernel is renormalised where it overhangs the border. This is the
    resize of jax.image.resize(method='bilinear', antialias=True) and tf.image.resize (tested against
    the former); a separable linear map, so applying it is a gather and a weighted sum per axis.
    """
    scale = source / target
    width = max(scale, 1.0)
    centre = (np.arange(target) + 0.5) * scale - 0.5
    first = np.floor(centre - width).astype(np.int64) + 1
    index = first[:, None] + np.arange(int(np.ceil(2 * width)) + 1)[None]
    weight = np.maximum(0.0, 1.0 - np.abs(centre[:, None] - index) / width)
    weight[(index < 0) | (index >= source)] = 0.0
    weight /= weight.sum(axis=1, keepdims=True)
    return np.clip(index, 0, source - 1).astype(np.int32), weight.astype(np.float32)


def _resize_axis(x, target: int, axis: int, xp):
    """Resample float x along the negative `axis` to `target` pixels (`resize_taps`)."""
    source = int(x.shape[axis])
    if source == target:
        return x
    index, weight = resize_taps(source, target)
    shape = (target,) + (1,) * (-axis - 1)
    out = 0.0
    for k in range(index.shape[1]):   # K whole-row gathers: XLA fuses these, not one [target, K] gather
        out = out + xp.take(x, index[:, k], axis=axis) * weight[:, k].reshape(shape)
    return out


def resize(x, height: int, width: int, xp=None):
    """Float images [.., H, W, C] -> [.., height, width, C] by `resize_taps` (rows, then columns)."""
    xp = xp or namespace(x)
    return _resize_axis(_resize_axis(_f32(xp, x), height, -3, xp), width, -2, xp)


def resize_image(image, size: int, xp=None):
    """RGB [.., H, W, 3] (uint8) -> [.., size, size, 3] uint8 (`resize`), rounded half to even and
    clipped to [0, 255]; an image of the right size is returned as it is."""
    xp = xp or namespace(image)
    if tuple(int(n) for n in image.shape[-3:-1]) == (size, size):
        return xp.asarray(image, dtype=xp.uint8)
    return xp.asarray(xp.clip(xp.round(resize(image, size, size, xp)), 0, 255), dtype=xp.uint8)


# ---------------------------------------------------------------- actions

def action_chunk(step, length, chunk: int, xp=None):
    """The T = `chunk` actions from each step: indices into the episode [..., T] and the pad mask [..., T].

    step [...] (int), length: episode lengths broadcastable to it. Past the episode's end the index
    repeats the last step and the mask is False (the loss ignores those actions).
    """
    xp = xp or namespace(step, length)
    index = step[..., None] + xp.arange(chunk, dtype=step.dtype)
    length = length[..., None]
    return xp.minimum(index, length - 1), index < length


# ---------------------------------------------------------------- the loader's and policy's fields

def raw_inputs(config, image, depth=None, intrinsics=None, extrinsics=None, ee_pos=None, ee_rot=None, *,
               ee_rot_format: str = "matrix", xp=None) -> dict:
    """An observation (per frame, or with any leading batch axes) -> the batch form's image and geometry
    fields (batch.py): image [.., S, S, 3] uint8 at model.vlm.image_size; depth [.., P, P] (metres)
    sampled at model.pen.map_size with pixel_u / pixel_v [.., P]; intrinsics [.., 3, 3], extrinsics
    [.., 4, 4] (camera -> base), ee_pos [.., 3]; ee_rot [.., 3, 3] from `ee_rot_format`.

    depth None (an RGB-only frame): zero depth, so every point is invalid, and identity cameras and pose.
    """
    xp = xp or namespace(image, depth)
    m = config.model
    size = m.pen.map_size
    out = {"image": resize_image(image, m.vlm.image_size, xp)}
    if depth is None:
        lead = tuple(int(n) for n in image.shape[:-3])
        grid = xp.broadcast_to(xp.arange(size, dtype=xp.float32), lead + (size,))
        eye = lambda n: xp.broadcast_to(xp.eye(n, dtype=xp.float32), lead + (n, n))  # noqa: E731
        out.update(depth=xp.zeros(lead + (size, size), dtype=xp.float32), pixel_u=grid, pixel_v=grid,
                   intrinsics=eye(3), extrinsics=eye(4), ee_pos=xp.zeros(lead + (3,), dtype=xp.float32),
                   ee_rot=eye(3))
        return out
    out["depth"], out["pixel_u"], out["pixel_v"] = sample_depth(depth, size, xp)
    out.update(intrinsics=_f32(xp, intrinsics), extrinsics=_f32(xp, extrinsics), ee_pos=_f32(xp, ee_pos),
               ee_rot=rotation_matrix(ee_rot, ee_rot_format, xp))
    return out


# ---------------------------------------------------------------- point map

def point_map(depth, pixel_u, pixel_v, intrinsics, extrinsics, ee_pos, ee_rot=None, *,
              frame: str = "ee_translation", far_clip: float = 3.0, workspace=None, xp=None):
    """End-effector-frame points [.., R, C, 3] and validity [.., R, C] of depth samples [.., R, C]
    (metres along the optical axis) taken at source columns pixel_u [.., C] and rows pixel_v [.., R].

    A sample back-projects to p = z ((u - cx) / fx, (v - cy) / fy, 1) in the camera, then to the base
    (extrinsics [.., 4, 4]), relative to the end-effector (ee_pos [.., 3]): p - ee_pos for
    'ee_translation' (the authors' code), R_ee^T (p - ee_pos) for 'ee_pose' (ee_rot [.., 3, 3]).
    Invalid points are 0 with valid False, never NaN: depth non-finite, <= 0 or >= far_clip; a
    non-finite point (a broken camera); outside workspace = (lower [3], upper [3]) if given.
    """
    if frame not in POINT_FRAMES:
        raise ValueError(f"model.point_frame must be one of {POINT_FRAMES}, got {frame!r}")
    if frame == "ee_pose" and ee_rot is None:
        raise ValueError("point_map: frame='ee_pose' needs ee_rot [.., 3, 3]")
    xp = xp or namespace(depth, intrinsics, extrinsics, ee_pos)
    depth, k, ext, ee = (_f32(xp, a) for a in (depth, intrinsics, extrinsics, ee_pos))
    valid = xp.isfinite(depth) & (depth > 0) & (depth < far_clip)
    z = xp.where(valid, depth, 0.0)
    a = (_f32(xp, pixel_u) - k[..., 0, 2, None]) / k[..., 0, 0, None]       # [.., C]
    b = (_f32(xp, pixel_v) - k[..., 1, 2, None]) / k[..., 1, 1, None]       # [.., R]
    cam = xp.stack([a[..., None, :] * z, b[..., :, None] * z, z], axis=-1)
    rot, trans = ext[..., :3, :3], ext[..., :3, 3] - ee
    if frame == "ee_pose":
        inv = xp.swapaxes(_f32(xp, ee_rot), -1, -2)
        rot, trans = xp.matmul(inv, rot), xp.einsum("...ij,...j->...i", inv, trans)
    points = xp.einsum("...ij,...rcj->...rci", rot, cam) + trans[..., None, None, :]
    valid = valid & xp.all(xp.isfinite(points), axis=-1)
    if workspace is not None:
        lower, upper = (_f32(xp, w) for w in workspace)
        valid = valid & xp.all((points >= lower) & (points <= upper), axis=-1)
    return xp.where(valid[..., None], points, 0.0), valid


# The config.data fields the jitted train step and `act` read (through model_inputs); the rest of
# config.data is the input pipeline's. training/loop.trainer_for keys its kept programs on these.
STEP_DATA_FIELDS = ("far_clip", "workspace_min", "workspace_max")


def model_inputs(batch, config, xp=None) -> dict:
    """The batch form (batch.py) -> what the model reads: the geometry fields become `points`
    [B, P, P, 3] and `point_valid` [B, P, P] in the end-effector frame; every other key passes through.

    Called unconditionally inside the jitted train step and `GeoVLAPolicy.act` (elementwise work that
    costs nothing on the accelerator, on a third of a point map's bytes shipped).
    """
    missing = [k for k in GEOMETRY_KEYS if k not in batch]
    if missing:
        from geovla_jax.shared.errors import BatchError

        raise BatchError(f"batch is missing {missing} (the geometry fields of batch.py); it has {sorted(batch)}")
    d = config.data             # only STEP_DATA_FIELDS: the loop keeps compiled steps keyed on them
    points, valid = point_map(*(batch[k] for k in GEOMETRY_KEYS), frame=config.model.point_frame,
                              far_clip=d.far_clip, workspace=(d.workspace_min, d.workspace_max), xp=xp)
    out = {k: v for k, v in batch.items() if k not in GEOMETRY_KEYS}
    out["points"], out["point_valid"] = points, valid
    return out

"""A float64 reference of the point map: every pixel back-projected by the documented formula, one at a time.

Deliberately naive (no shared code with geovla_jax/shared/transforms.py), so tests compare the one definition
with the formula itself rather than with another copy of it.
"""

import numpy as np


def reference_points(depth, k, ext, ee, rot=None, frame="ee_translation", far_clip=3.0, lower=None, upper=None):
    """depth [H, W], K [3, 3], camera -> base [4, 4], ee_pos [3], ee_rot [3, 3] -> ([H, W, 3], [H, W]) float64."""
    h, w = depth.shape
    points, valid = np.zeros((h, w, 3)), np.zeros((h, w), bool)
    k_inv = np.linalg.inv(np.asarray(k, np.float64))
    ext, ee = np.asarray(ext, np.float64), np.asarray(ee, np.float64)
    for i in range(h):
        for j in range(w):
            z = float(depth[i, j])
            if not (np.isfinite(z) and 0 < z < far_clip):
                continue
            p = ext[:3, :3] @ (z * k_inv @ np.array([j, i, 1.0])) + ext[:3, 3] - ee
            if frame == "ee_pose":
                p = np.asarray(rot, np.float64).T @ p
            if lower is None or np.all((p >= lower) & (p <= upper)):
                points[i, j], valid[i, j] = p, True
    return points, valid

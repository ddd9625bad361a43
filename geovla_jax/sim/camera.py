"""Batched RGB-D camera: a tiled, culled ray caster with `mjx.ray`'s semantics, in `geometry`'s conventions.

Why rays: `mjx.render` needs the Warp backend (not installed). Each pixel's ray direction is
R @ ((u - cx) / fx, (v - cy) / fy, 1), whose camera-z component is 1, so the ray parameter *is* the depth
along the optical axis (not the ray length), exactly what `geometry.depth_to_points` back-projects.
No hit -> depth 0 (invalid). Colour is the hit geom's per-world `geom_rgba` with Lambert shading from one
fixed light plus ambient.

Why a caster of our own: `mjx.ray` (kept as `render_mjx_ray`, the parity reference) tests every ray
against every geom and, vmapped over pixels, materialises [rays, geoms, 3] frames (71 GiB at 4096 worlds).
`render_batch` returns the same hits (which geoms count, the distance, the geom id on ties: `mjx.ray`'s
first-in-type-order rule) for plane / sphere / capsule / box scenes, with much less work:
  - planes are tested at every pixel (few and cheap); every other geom gets a bounding sphere whose
    screen rectangle (exact tangent bounds) makes it a candidate of the T x T pixel tiles it can cover,
    listed per geom type nearest-first (by the sphere's nearest depth);
  - round r tests each tile's r-th block of `k_slots` candidates per type, unless the block's sphere lies
    behind every ray's current hit in the tile (a tile with a ray that has hit nothing keeps them all);
    only tiles with such work are gathered, `batch_tiles` at a time, so cost follows each tile's own
    candidates rather than the worst tile's, and the rounds end when no candidate can win anywhere;
  - a block's slots are unrolled element-wise ops with a running (distance, rank) minimum, which XLA
    fuses into one pass over the rays (no [rays, geoms] buffer); worlds go through `lax.map` `chunk`
    at a time, so memory is bounded at any world count.
The geom order (ids per type, tie ranks) comes from the model's static geom types alone; sizes, colours,
poses and camera are per world. `with_hits=True` reports ray-primitive tests per frame (the cost proxy).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from geovla_jax.shared import geometry

LIGHT_DIR = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
AMBIENT = 0.4

PLANE, SPHERE, CAPSULE, BOX = (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_SPHERE),
                               int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_BOX))
TYPE_ORDER = (PLANE, SPHERE, CAPSULE, BOX)   # mjx.ray concatenates hits in this order; argmin keeps the first
MINVAL = mujoco.mjMINVAL
# Bounding spheres grow by this much (relative, absolute metres) and screen rectangles by half a pixel, so
# float rounding in either caster can never cull a geom that `mjx.ray` would hit.
BOUND_REL, BOUND_ABS, PIXEL_MARGIN = 1e-4, 1e-5, 0.5
TILE, K_SLOTS, CHUNK = 16, 4, 256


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


# ---------------------------------------------------------------- ray-primitive distances
# Each takes a geom-local ray origin o and direction v as (x, y, z) tuples of broadcastable arrays and
# returns the distance (inf = miss), with `mjx.ray`'s formulas so that both casters round alike.

def _safe(x):
    return x + MINVAL * (x == 0)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _to_local(mat, vec):
    """mat^T @ vec for a geom frame given as its 9 row-major entries and a vector as an (x, y, z) tuple."""
    return tuple(mat[i] * vec[0] + mat[3 + i] * vec[1] + mat[6 + i] * vec[2] for i in range(3))


def _roots(a, b, c):
    """Non-negative roots of a x^2 + 2 b x + c = 0 (inf where none)."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0))
    x0, x1 = (-b - sq) / _safe(a), (-b + sq) / _safe(a)
    none = det < MINVAL
    return jnp.where(none | (x0 < 0), jnp.inf, x0), jnp.where(none | (x1 < 0), jnp.inf, x1)


def _plane_dist(size, o, v):
    """Front face only, inside the rendered rectangle where a half size is > 0."""
    x = -(o[2] / _safe(v[2]))
    ok = (v[2] <= -MINVAL) & (x >= 0)
    for i in (0, 1):
        ok &= (size[i] <= 0) | (jnp.abs(o[i] + x * v[i]) <= size[i])
    return jnp.where(ok, x, jnp.inf)


def _sphere_dist(size, o, v):
    x0, x1 = _roots(_dot(v, v), _dot(v, o), _dot(o, o) - size[0] * size[0])
    return jnp.where(jnp.isinf(x0), x1, x0)


def _capsule_dist(size, o, v):
    r, h = size[0], size[1]
    x0, x1 = _roots(v[0] * v[0] + v[1] * v[1], v[0] * o[0] + v[1] * o[1], o[0] * o[0] + o[1] * o[1] - r * r)
    x = jnp.where(jnp.isinf(x0), x1, x0)
    x = jnp.where(jnp.abs(o[2] + x * v[2]) <= h, x, jnp.inf)
    vv = _dot(v, v)
    for sign in (1, -1):                          # top cap keeps z >= h, bottom cap z <= -h
        dif = (o[0], o[1], o[2] - sign * h)
        for root in _roots(vv, _dot(v, dif), _dot(dif, dif) - r * r):
            z = o[2] + root * v[2]
            x = jnp.where(((z >= h) if sign > 0 else (z <= -h)) & (root < x), root, x)
    return x


def _box_dist(size, o, v):
    best = jnp.inf
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        vi = _safe(v[i])
        for x in ((size[i] - o[i]) / vi, -((size[i] + o[i]) / vi)):
            ok = (jnp.abs(o[j] + x * v[j]) <= size[j]) & (jnp.abs(o[k] + x * v[k]) <= size[k]) & (x >= 0)
            best = jnp.minimum(best, jnp.where(ok, x, jnp.inf))
    return best


DIST_FN = {PLANE: _plane_dist, SPHERE: _sphere_dist, CAPSULE: _capsule_dist, BOX: _box_dist}


# ---------------------------------------------------------------- shading (both casters) and the reference

def _local_normal(gtype, size, local):
    """Outward unit normal (x, y, z) in the hit geom's frame: plane +z, sphere radial, capsule radial
    from its axis segment, box the face of the largest |local| / size (first on ties)."""
    axis_z = jnp.clip(local[2], -size[1], size[1])
    ratio = [jnp.abs(c) / jnp.maximum(s, 1e-6) for c, s in zip(local, size)]
    face = [(ratio[0] >= ratio[1]) & (ratio[0] >= ratio[2])]
    face += [~face[0] & (ratio[1] >= ratio[2]), ~face[0] & (ratio[1] < ratio[2])]
    by_type = {PLANE: (0.0, 0.0, 1.0), SPHERE: local, CAPSULE: (local[0], local[1], local[2] - axis_z)}
    normal = [jnp.where(f, jnp.sign(c), 0.0) for f, c in zip(face, local)]           # box (the default)
    for t, n in by_type.items():
        normal = [jnp.where(gtype == t, a, b) for a, b in zip(n, normal)]
    norm = jnp.maximum(jnp.sqrt(_dot(normal, normal)), 1e-9)
    return [c / norm for c in normal]


def _shade(geom_type, xpos, xmat, size, rgba, origin, dirs, dist, gid, height, width):
    """Image uint8 [H,W,3] and depth [H,W] from per-ray hits (dist [P], gid [P], -1 = miss).

    Lambert shading of the hit geom's colour by its outward normal turned towards the camera; one gather
    per field from [G] vectors and element-wise math per pixel, which XLA fuses into one pass.
    """
    hit = gid >= 0
    g = jnp.maximum(gid, 0)
    table = jnp.concatenate([xpos, xmat.reshape(-1, 9), size, rgba[:, :3],
                             jnp.asarray(geom_type, xpos.dtype)[:, None]], axis=-1).T        # [19, G]
    table = [column[g] for column in table]          # 19 gathers of [P] that fuse into their consumers
    pos, mat, gsize, albedo, gtype = table[0:3], table[3:12], table[12:15], table[15:18], table[18]
    ray = tuple(dirs.T)
    point = [origin[i] + dist * ray[i] for i in range(3)]
    local = _to_local(mat, [point[i] - pos[i] for i in range(3)])
    n = _local_normal(gtype, gsize, local)
    normal = [mat[3 * i] * n[0] + mat[3 * i + 1] * n[1] + mat[3 * i + 2] * n[2] for i in range(3)]
    flip = jnp.where(_dot(normal, ray) > 0, -1.0, 1.0)                       # the side facing the camera
    lambert = flip * _dot(normal, tuple(LIGHT_DIR.astype(np.float32)))
    light = AMBIENT + (1 - AMBIENT) * jnp.clip(lambert, 0.0, 1.0)
    rgb = jnp.stack([jnp.where(hit, albedo[i] * light, 0.0) for i in range(3)], axis=-1)
    image = jnp.clip(jnp.round(rgb * 255), 0, 255).astype(jnp.uint8).reshape(height, width, 3)
    depth = jnp.where(hit, dist, 0.0).astype(jnp.float32).reshape(height, width)
    return image, depth


def render_mjx_ray(m: mjx.Model, d: mjx.Data, intrinsics, cam_to_base, height: int, width: int):
    """The reference caster: one world through `mjx.ray` per pixel (every geom, every ray); as `render`."""
    origin, dirs = pixel_rays(intrinsics, cam_to_base, height, width)
    dist, gid = jax.vmap(lambda vec: mjx.ray(m, d, origin, vec))(dirs)
    return _shade(m.geom_type, d.geom_xpos, d.geom_xmat, m.geom_size, m.geom_rgba, origin, dirs, dist, gid,
                  height, width)


# ---------------------------------------------------------------- static geom order from the model

@dataclasses.dataclass(frozen=True)
class GeomOrder:
    """Static geom bookkeeping: ids per type in `mjx.ray`'s order, each geom's tie-break rank."""
    ids: dict                 # geom type -> int array of geom ids (ascending)
    rank: np.ndarray          # [G] position of each geom in mjx.ray's concatenation
    geom_of_rank: np.ndarray  # [G]
    geom_type: np.ndarray     # [G]


def geom_order(m) -> GeomOrder:
    """From an MjModel or mjx.Model; every geom counts (env.py calls mjx.ray with its defaults)."""
    gtype = np.asarray(m.geom_type).astype(int)
    bad = [g for g in range(len(gtype)) if gtype[g] not in TYPE_ORDER]
    if bad:
        names = {int(t): mujoco.mjtGeom(t).name for t in set(gtype[bad])}
        raise ValueError(f"camera: geoms {bad} have types {sorted(names.values())}; the ray caster renders "
                         "plane / sphere / capsule / box geoms only")
    ids = {t: np.nonzero(gtype == t)[0] for t in TYPE_ORDER}
    geom_of_rank = np.concatenate([ids[t] for t in TYPE_ORDER]).astype(np.int32)
    rank = np.empty_like(geom_of_rank)
    rank[geom_of_rank] = np.arange(len(gtype), dtype=np.int32)
    return GeomOrder(ids=ids, rank=rank, geom_of_rank=geom_of_rank, geom_type=gtype)


def visible(geom_matid, mat_rgba, geom_rgba):
    """[.., G] bool: mjx.ray skips a geom whose own alpha is 0 without a material, or whose material's is."""
    mat_alpha = jnp.asarray(mat_rgba)[jnp.maximum(geom_matid, 0), 3] if mat_rgba.shape[0] else 1.0
    return jnp.where(geom_matid >= 0, mat_alpha != 0, geom_rgba[..., 3] != 0)


def bound_radius(order: GeomOrder, size):
    """[.., G] bounding-sphere radius of each non-plane geom, inflated (planes: 0, never used)."""
    t = jnp.asarray(order.geom_type)
    r = jnp.select([t == SPHERE, t == CAPSULE, t == BOX],
                   [size[..., 0], size[..., 0] + size[..., 1], jnp.linalg.norm(size, axis=-1)], 0.0)
    return r * (1 + BOUND_REL) + BOUND_ABS


# ---------------------------------------------------------------- the tiled caster

def _tiles(height: int, width: int, tile: int):
    """Pixel u, v [n_tiles, T*T] (numpy) of the image padded to whole tiles, and which lie inside it."""
    th, tw = -(-height // tile), -(-width // tile)
    v, u = np.mgrid[0:th * tile, 0:tw * tile].astype(np.float32)

    def split(a):
        return a.reshape(th, tile, tw, tile).transpose(0, 2, 1, 3).reshape(th * tw, tile * tile)
    return split(u), split(v), split((u < width) & (v < height))


def _untile(a, height: int, width: int, tile: int):
    """[n_tiles, T*T] -> [H*W] in row-major pixel order (inverse of `_tiles`' split, cropped)."""
    th, tw = -(-height // tile), -(-width // tile)
    full = a.reshape(th, tw, tile, tile).transpose(0, 2, 1, 3).reshape(th * tile, tw * tile)
    return full[:height, :width].reshape(-1)


def _keep_nearest(best, d, rank):
    """Running (distance, rank) minimum: ties go to the lower rank, as mjx.ray's argmin does."""
    best_d, best_r = best
    better = (d < best_d) | ((d == best_d) & (rank < best_r))
    return jnp.where(better, d, best_d), jnp.where(better, rank, best_r)


def _screen_candidates(ids, xpos, radius, vis, intrinsics, cam_to_base, tu, tv, tile):
    """One world: candidates [n_tiles, G_t] (bounding sphere's screen rectangle meets the tile), near depth [G_t]."""
    c = (xpos[ids] - cam_to_base[:3, 3]) @ cam_to_base[:3, :3]          # camera frame [G_t, 3]
    r = radius[ids]
    front, back = c[:, 2] - r, c[:, 2] + r
    ahead = front > 1e-6
    a = jnp.where(ahead, c[:, 2] ** 2 - r ** 2, 1.0)

    def pixel_range(axis, f, centre):
        # x of the planes {X = x Z} tangent to the sphere: a x^2 - 2 c_a c_z x + c_a^2 - r^2 = 0
        ca = c[:, axis]
        s = r * jnp.sqrt(jnp.maximum(ca ** 2 + c[:, 2] ** 2 - r ** 2, 0.0))
        lo, hi = f * (ca * c[:, 2] - s) / a + centre, f * (ca * c[:, 2] + s) / a + centre
        return jnp.minimum(lo, hi) - PIXEL_MARGIN, jnp.maximum(lo, hi) + PIXEL_MARGIN

    u_lo, u_hi = pixel_range(0, intrinsics[0, 0], intrinsics[0, 2])
    v_lo, v_hi = pixel_range(1, intrinsics[1, 1], intrinsics[1, 2])
    t_u0, t_v0 = jnp.asarray(tu[:, :1]), jnp.asarray(tv[:, :1])             # tile corners [n_tiles, 1]
    meets = (u_lo <= t_u0 + tile - 1) & (u_hi >= t_u0) & (v_lo <= t_v0 + tile - 1) & (v_hi >= t_v0)
    # A sphere reaching behind the image plane may cover any pixel; one wholly behind the eye none.
    return vis[ids] & (back >= 0) & (meets | ~ahead), front


def _cast_chunk(order: GeomOrder, xpos, xmat, size, vis, intrinsics, cam_to_base, height, width, tile, k_slots,
                batch_tiles):
    """Nearest hits of C worlds: distance [C, H*W] (-1 = miss), geom id [C, H*W] (-1), and counters.

    Rows are the C * n_tiles tiles of the chunk. Planes are tested on every row; then each round r, for
    each geom type, the rows whose r-th block of `k` nearest candidates can still beat a ray of the tile
    are compacted and processed `batch_tiles` rows at a time (gather, k unrolled slots, scatter back).
    """
    n_world = xpos.shape[0]
    tu, tv, inside = _tiles(height, width, tile)
    n_tiles, n_pix = tu.shape
    rows = n_world * n_tiles
    cap = max(1, min(batch_tiles, rows))
    origin = jnp.einsum("cgji,cgj->cgi", xmat, cam_to_base[:, None, :3, 3] - xpos)   # geom-local eye
    # One row per geom (size 3, local eye 3, frame 9): a slot gathers a single [B, 15] block.
    table = jnp.concatenate([size, origin, xmat.reshape(n_world, -1, 9)], axis=-1)
    rank = jnp.asarray(order.rank)

    def rays(k, rot, u, v):
        """Directions (3 x [.., P]) for intrinsics k [.., 3, 3], rotations rot [.., 3, 3] and pixels u, v
        [.., P], as `pixel_rays` forms them."""
        x = (u - k[..., 0, 2, None]) / k[..., 0, 0, None]
        y = (v - k[..., 1, 2, None]) / k[..., 1, 1, None]
        return tuple(x * rot[..., i, 0, None] + y * rot[..., i, 1, None] + rot[..., i, 2, None] for i in range(3))

    def dist(gtype, params, dirs):
        """Distances [.., P] from rays to the geoms whose table rows are params [.., 15]."""
        cols = tuple(jnp.moveaxis(params, -1, 0)[..., None])                  # 15 x [.., 1]
        return DIST_FN[gtype](cols[0:3], cols[3:6], _to_local(cols[6:], dirs))

    # Planes at every pixel, laid out [C, n_tiles, P] so that nothing depends on a constant index array.
    dense = rays(intrinsics[:, None], cam_to_base[:, None, :3, :3], jnp.asarray(tu)[None], jnp.asarray(tv)[None])
    fills = (jnp.inf, len(order.rank))                                # a miss: no distance, no rank
    best = tuple(jnp.full((n_world, n_tiles, n_pix), f, dt) for f, dt in zip(fills, (jnp.float32, jnp.int32)))
    for g in order.ids[PLANE]:
        d = jnp.where(vis[:, g, None, None], dist(PLANE, table[:, g, None], dense), jnp.inf)
        best = _keep_nearest(best, d, rank[g])
    # `cap` spare rows at the end take the writes of a batch's empty slots, so scatters never collide.
    best = tuple(jnp.concatenate([b.reshape(rows, n_pix), jnp.full((cap, n_pix), f, b.dtype)])
                 for b, f in zip(best, fills))

    radius = bound_radius(order, size)
    groups = []          # (type, k, blocks, sorted_ids [rows, L] geom ids nearest first, near [rows, L] depths,
                         #  inf past the list)
    for t in TYPE_ORDER[1:]:
        ids = order.ids[t]
        if not len(ids):
            continue
        cand, front = jax.vmap(_screen_candidates, (None, 0, 0, 0, 0, 0, None, None, None))(
            ids, xpos, radius, vis, intrinsics, cam_to_base, tu, tv, tile)
        near = jnp.where(cand, front[:, None, :], jnp.inf).reshape(rows, len(ids))
        by_depth = jnp.argsort(near, axis=1)
        k = min(k_slots, len(ids))
        blocks = -(-len(ids) // k)
        pad = ((0, 0), (0, (blocks + 1) * k - len(ids)))     # a spare block of non-candidates past the end
        groups.append((t, k, blocks, jnp.pad(jnp.asarray(ids)[by_depth], pad),
                       jnp.pad(jnp.take_along_axis(near, by_depth, 1), pad, constant_values=jnp.inf)))

    def tile_bound(best_d):
        """Farthest current hit of each row [rows]; inf while any of its rays misses."""
        per_tile = jnp.where(jnp.asarray(inside), best_d[:rows].reshape(n_world, n_tiles, n_pix), -jnp.inf)
        return jnp.max(per_tile, axis=2).reshape(rows)

    def can_win(near, bound):
        return jnp.isfinite(near) & (near <= bound)      # inf marks the end of a candidate list

    def pending(r, bound, k, blocks, near):
        return can_win(near[:, jnp.minimum(r, blocks) * k], bound)

    def cond(carry):
        r, best, _ = carry
        bound = tile_bound(best[0])
        return jnp.any(jnp.stack([jnp.any(pending(r, bound, k, n, near)) for _, k, n, _, near in groups]
                                 + [jnp.array(False)]))

    def round_(carry):
        r, best, counts = carry
        bound = tile_bound(best[0])
        for t, k, blocks, sorted_ids, near in groups:
            todo = pending(r, bound, k, blocks, near)
            queue = jnp.nonzero(todo, size=rows + cap, fill_value=rows)[0]
            start = jnp.minimum(r, blocks) * k + jnp.arange(k)

            def batch(b, state, t=t, k=k, sorted_ids=sorted_ids, near=near, queue=queue, start=start):
                best, counts = state
                row = jax.lax.dynamic_slice_in_dim(queue, b * cap, cap)
                full = row < rows
                src = jnp.minimum(row, rows - 1)
                dst = jnp.where(full, row, rows + jnp.arange(cap))
                w, tl = src // n_tiles, src % n_tiles
                geoms = sorted_ids[src[:, None], start]                          # [cap, k]
                active = can_win(near[src[:, None], start], bound[src][:, None]) & full[:, None]
                dirs = rays(intrinsics[w], cam_to_base[w, :3, :3], jnp.asarray(tu)[tl], jnp.asarray(tv)[tl])
                mine = (best[0][dst], best[1][dst])
                for s in range(k):
                    d = jnp.where(active[:, s:s + 1], dist(t, table[w, geoms[:, s]], dirs), jnp.inf)
                    mine = _keep_nearest(mine, d, rank[geoms[:, s]][:, None])
                best = tuple(b.at[dst].set(m, unique_indices=True) for b, m in zip(best, mine))
                return best, counts + jnp.stack([jnp.sum(active) * n_pix, cap * k * n_pix, 1])

            n_batches = -(-jnp.sum(todo) // cap)
            best, counts = jax.lax.fori_loop(0, n_batches, batch, (best, counts))
        return r + 1, best, counts

    counts = jnp.zeros(3, jnp.int32)      # active ray tests, computed ray tests, batches
    r, best, counts = jax.lax.while_loop(cond, round_, (jnp.int32(0), best, counts))

    def per_world(a):
        return jax.vmap(lambda x: _untile(x, height, width, tile))(a[:rows].reshape(n_world, n_tiles, n_pix))
    d, best_rank = per_world(best[0]), per_world(best[1])
    hit = jnp.isfinite(d)
    gid = jnp.where(hit, jnp.asarray(order.geom_of_rank)[jnp.minimum(best_rank, len(order.rank) - 1)], -1)
    return jnp.where(hit, d, -1.0), gid, dict(rounds=r, active_tests=counts[0], computed_tests=counts[1],
                                             batches=counts[2])


def _per_world(x, n: int, ndim_of_one: int):
    """A per-world [N, ...] array, broadcasting one shared by all worlds."""
    x = jnp.asarray(x)
    return x if x.ndim > ndim_of_one else jnp.broadcast_to(x, (n,) + x.shape)


def render_batch(m: mjx.Model, d: mjx.Data, intrinsics, cam_to_base, height: int, width: int, *,
                 geom_size=None, geom_rgba=None, tile: int = TILE, k_slots: int = K_SLOTS, chunk: int = CHUNK,
                 batch_tiles: int | None = None, with_hits: bool = False):
    """Worlds at once: image uint8 [N,H,W,3] and depth float32 [N,H,W], as `render` gives per world.

    `d` is batched over [N] (only geom_xpos / geom_xmat are read); geom_size [N,G,3] / geom_rgba [N,G,4]
    give per-world sizes and colours (default: m's); intrinsics [3,3] or [N,3,3]; cam_to_base [N,4,4].
    Caster options: tile (pixels a side), k_slots (geoms per type per round), chunk (worlds per lax.map
    step), batch_tiles (tiles per gathered batch; default an eighth of a chunk's). `with_hits` adds a
    dict: dist [N,H*W] and gid [N,H*W] as `mjx.ray` returns them, and counters: rounds (most in a
    chunk), and summed over chunks active_tests (ray-primitive tests of candidates that could win),
    computed_tests (those the batches computed, padding included) and batches.
    """
    order = geom_order(m)
    n, g = d.geom_xpos.shape[:2]
    args = dict(xpos=d.geom_xpos, xmat=d.geom_xmat,
                size=_per_world(m.geom_size if geom_size is None else geom_size, n, 2),
                rgba=_per_world(m.geom_rgba if geom_rgba is None else geom_rgba, n, 2),
                K=_per_world(intrinsics, n, 2), cam=_per_world(cam_to_base, n, 2))
    want = dict(xpos=(n, g, 3), xmat=(n, g, 3, 3), size=(n, g, 3), rgba=(n, g, 4), K=(n, 3, 3), cam=(n, 4, 4))
    names = dict(xpos="geom_xpos", xmat="geom_xmat", size="geom_size", rgba="geom_rgba", K="intrinsics",
                 cam="cam_to_base")
    for key, arr in args.items():
        if arr.shape != want[key] or g != len(order.rank):
            raise ValueError(f"camera.render_batch: {names[key]} has shape {arr.shape}, expected {want[key]} "
                             f"for {n} worlds of the model's {len(order.rank)} geoms")
    c = min(chunk, n)
    n_pad = -(-n // c) * c
    cap = batch_tiles or max(1, c * (-(-height // tile)) * (-(-width // tile)) // 8)

    def one_chunk(a):
        vis = visible(m.geom_matid, m.mat_rgba, a["rgba"])
        dist, gid, counts = _cast_chunk(order, a["xpos"], a["xmat"], a["size"], vis, a["K"], a["cam"], height,
                                        width, tile, k_slots, cap)

        def shade(xpos, xmat, size, rgba, K, cam, dist, gid):
            origin, dirs = pixel_rays(K, cam, height, width)
            return _shade(order.geom_type, xpos, xmat, size, rgba, origin, dirs, dist, gid, height, width)
        image, depth = jax.vmap(shade)(a["xpos"], a["xmat"], a["size"], a["rgba"], a["K"], a["cam"], dist, gid)
        return image, depth, dict(dist=dist, gid=gid) if with_hits else {}, counts

    # Pad to whole chunks with copies of world 0; lax.map keeps one chunk's intermediates alive at a time.
    chunks = {k: jnp.concatenate([v, jnp.broadcast_to(v[:1], (n_pad - n,) + v.shape[1:])]).reshape(
        (n_pad // c, c) + v.shape[1:]) for k, v in args.items()}
    image, depth, hits, counts = jax.lax.map(one_chunk, chunks)
    image, depth, hits = jax.tree_util.tree_map(lambda x: x.reshape((n_pad,) + x.shape[2:])[:n], (image, depth, hits))
    if with_hits:
        totals = {k: jnp.sum(v.astype(jnp.float32)) for k, v in counts.items() if k != "rounds"}
        return image, depth, dict(hits, rounds=jnp.max(counts["rounds"]), **totals)
    return image, depth


def render(m: mjx.Model, d: mjx.Data, intrinsics, cam_to_base, height: int, width: int):
    """One world's RGB uint8 [H,W,3] and depth float32 [H,W] (metres along the optical axis, 0 = no hit)."""
    one = jax.tree_util.tree_map(lambda x: x[None], d)
    image, depth = render_batch(m, one, intrinsics, cam_to_base[None], height, width)
    return image[0], depth[0]

"""The sampler of LIBERO-style initial states: where each entity of a world starts, from its task's tables.

Apart from env.py because it is LIBERO's placement rule (BDDL regions, rejection sampling of footprints,
attachment to an owner), which decides what a world looks like at reset, while env.py turns those poses
into MJX state and steps it: each can be read and changed without the other. Everything here is traced
per world (env's reset vmaps it) and draws only from the key it is given, so a seeded init is the same
state on every run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from geovla_jax.sim import layout

MAX_DEPTH = 3                                  # placement levels: on a fixture, on an object on it, ...
CANDIDATES = 16                                # initial-placement draws per entity (rejection sampling)
PLACE_MARGIN = 0.005                           # m kept between footprints at placement


def _rot_z(yaw, v):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], -1)


def _world_half(half, yaw):
    """Half extents (x, y) of the world-axis box around a footprint of half extents `half` turned by yaw."""
    c, s = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
    return jnp.stack([c * half[..., 0] + s * half[..., 1], s * half[..., 0] + c * half[..., 1]], -1)


def place(key, tables, arts):
    """World poses (pos [E, 3], yaw [E]) of every entity and the articulations' joint values [A].

    `tables` is one world's row of its task's layout.TaskTables, `arts` the scene's env.Articulations.
    Entities on the table go first by rejection sampling, then attached ones follow their owners, level
    by level.
    """
    E = tables.ent_kind.shape[0]
    k_xy, k_yaw, k_range, k_jit, k_art = jax.random.split(key, 5)
    which = jnp.minimum((jax.random.uniform(k_range, (E,)) * tables.ent_nranges).astype(jnp.int32),
                        tables.ent_nranges - 1)
    box = tables.ent_ranges[jnp.arange(E), which]
    cand = box[:, None, :2] + jax.random.uniform(k_xy, (E, CANDIDATES, 2)) * (box[:, None, 2:] - box[:, None, :2])
    ylo, yhi = tables.ent_yaw[:, :1], tables.ent_yaw[:, 1:]
    cyaw = ylo + jax.random.uniform(k_yaw, (E, CANDIDATES)) * (yhi - ylo)
    # Rejection sampling as LIBERO's placement does: each table entity takes its first candidate whose
    # footprint (world-axis box around the yawed footprint) clears those placed before it.
    half = tables.ent_half
    on_table = tables.ent_kind == layout.PLACE_TABLE

    def place_one(e, carry):          # a loop, not unrolled: one body to compile for any scene size
        xy, yaw = carry
        reach = _world_half(half[e], cyaw[e])[:, None, :] + _world_half(half, yaw)[None] + PLACE_MARGIN
        hits = jnp.all(jnp.abs(cand[e][:, None, :] - xy[None]) < reach, -1) & (on_table & (jnp.arange(E) < e))[None]
        pick = jnp.argmax(~jnp.any(hits, -1))
        return xy.at[e].set(cand[e, pick]), yaw.at[e].set(cyaw[e, pick])
    xy, yaw = jax.lax.fori_loop(0, E, place_one, (cand[:, 0], cyaw[:, 0]))
    lo, hi = tables.art_init[:, 0], tables.art_init[:, 1]
    q = lo + jax.random.uniform(k_art, lo.shape) * (hi - lo)
    pos = jnp.concatenate([xy, tables.ent_dz[:, None]], -1)
    art = jnp.maximum(tables.ent_art, 0)
    q_all = q if q.shape[0] else jnp.zeros(1)
    offset = jnp.asarray(arts.pos)[art] + jnp.where(jnp.asarray(arts.slide)[art][:, None],
                                                    jnp.asarray(arts.axis)[art] * q_all[art][:, None], 0.0)
    offset = jnp.where((tables.ent_art >= 0)[:, None], offset, 0.0)
    jitter = jax.random.uniform(k_jit, (E, 2), minval=-1.0, maxval=1.0) * tables.ent_jitter[:, None]
    local = tables.ent_local + offset + jnp.concatenate([jitter, jnp.zeros((E, 1))], -1)
    attached = tables.ent_kind == layout.PLACE_ATTACHED
    owner = jnp.maximum(tables.ent_owner, 0)
    for _ in range(MAX_DEPTH):
        world = pos[owner] + _rot_z(yaw[owner], local) + jnp.stack([0 * yaw, 0 * yaw, tables.ent_dz], -1)
        pos = jnp.where(attached[:, None], world, pos)
        yaw = jnp.where(attached, yaw[owner], yaw)
    return pos, yaw, q


def table_places(tables, pos, yaw, static, n_fixtures: int):
    """Place points [G, 3] of the goal rows, those into table regions moved to the spot of the region (a
    5 x 5 grid over it) whose footprint for the moved object is farthest from the static things on the
    table (LIBERO's regions are for round objects; our boxes would otherwise land on a neighbour).
    `static` [E]: entities present and not riding in a slot; entities are the fixtures, then objects."""
    u = jnp.linspace(-0.8, 0.8, 5)
    grid = jnp.stack(jnp.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)           # [C, 2]
    half = tables.ent_half
    ent_half = _world_half(half, yaw)
    low = static & (pos[:, 2] < 0.05)                                                  # on the table
    out = tables.goal_place
    for g in range(tables.goal_kind.shape[0]):
        obj = n_fixtures + jnp.maximum(tables.slot_obj[tables.goal_slot[g]], 0)
        spots = tables.goal_centre[g] + grid * tables.goal_half[g]                     # [C, 2]
        gap = jnp.abs(spots[:, None] - pos[None, :, :2]) - half[obj][None, None] - ent_half[None]
        clearance = jnp.max(gap, -1)                                                   # > 0: apart
        clearance = jnp.min(jnp.where(low[None] & (jnp.arange(pos.shape[0]) != obj)[None], clearance, 1.0), -1)
        score = jnp.minimum(clearance, 0.02) - 0.01 * jnp.linalg.norm(grid, axis=-1)
        best = spots[jnp.argmax(score)]
        table = (tables.goal_kind[g] == layout.GOAL_IN) & (tables.goal_body[g] == 0)
        out = out.at[g, :2].set(jnp.where(table, best, out[g, :2]))
    return out

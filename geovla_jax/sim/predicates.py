"""LIBERO-style goal predicates in JAX, evaluated per world from MJX data.

On(a, b):   a rests on b's top face: not held, bottom of a within 1.2 cm of b's top, a's centre inside
            b's top face (shrunk by 5 mm), and a nearly still (< 5 cm/s).
In(a, c):   the same contact test against the floor of container c (bowl, basket, drawer tray), with
            a's centre inside the floor shrunk by the wall thickness: inside the container's region.
Open/Close: drawer slide position above 12 cm / below 1 cm (range 0-17 cm).
TurnOn/Off: knob angle above 1.2 rad / below 0.3 rad (range 0-1.7 rad).
Goals are rows (predicate, a, b) of int32; predicate NONE is always true (padding for 1-goal tasks).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from geovla_jax.sim import scene

PREDICATES = ("none", "on", "in", "open", "close", "turn_on", "turn_off")
PRED = {name: i for i, name in enumerate(PREDICATES)}
# Entities a goal can name; the geom whose top face is the entity's supporting surface.
ENTITIES = ("obj0", "obj1", "obj2", "plate", "bowl", "basket", "drawer", "cabinet", "stove", "knob")
ENTITY = {name: i for i, name in enumerate(ENTITIES)}
SURFACE_GEOM = ("obj0", "obj1", "obj2", "plate", "bowl_floor", "basket_floor", "drawer_tray",
                "cabinet_top", "stove_base", "knob_hub")
WALL = 0.01            # region shrink for In (wall thickness + margin), m
EDGE = 0.005           # region shrink for On, m
Z_TOL = 0.012          # |bottom(a) - top(b)| for touching, m
STILL = 0.05           # m/s
DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.01
KNOB_ON, KNOB_OFF = 1.2, 0.3


def surface_geoms(index: scene.SceneIndex) -> np.ndarray:
    return np.array([index.geom[name] for name in SURFACE_GEOM])


def vertical_half_extent(geom_type, size, xmat):
    """Half height along world z of a box (|R[2,:]| . size) or sphere (radius); [...]."""
    box = jnp.sum(jnp.abs(xmat[..., 2, :]) * size, axis=-1)
    return jnp.where(geom_type == 2, size[..., 0], box)


def entity_geometry(m, d, index: scene.SceneIndex):
    """Per entity: centre xy [E,2], top z [E], bottom z [E], half extents xy [E,2]."""
    g = surface_geoms(index)
    size = m.geom_size[g]
    xpos = d.geom_xpos[g]
    gtype = jnp.asarray(np.asarray(m.geom_type)[g])
    half_z = vertical_half_extent(gtype, size, d.geom_xmat[g])
    half_xy = jnp.where((gtype == 2)[:, None], size[:, :1], size[:, :2])
    return xpos[:, :2], xpos[:, 2] + half_z, xpos[:, 2] - half_z, half_xy


def held(d, index: scene.SceneIndex):
    """[3] whether each free object is attached to the hand."""
    return d.eq_active[index.grasp_eq[:3]]


def _rests_on(a, b, shrink, m, d, index):
    xy, top, bottom, half = entity_geometry(m, d, index)
    inside = jnp.all(jnp.abs(xy[a] - xy[b]) <= jnp.maximum(half[b] - shrink, 0.0))
    touching = jnp.abs(bottom[a] - top[b]) <= Z_TOL
    obj = jnp.clip(a, 0, 2)
    lin_vel = d.qvel[jnp.asarray(index.object_dof)[obj] + jnp.arange(3)]
    still = jnp.linalg.norm(lin_vel) < STILL
    free = ~held(d, index)[obj]
    return (a < 3) & (a != b) & inside & touching & still & free


def goal_holds(goal, m, d, index: scene.SceneIndex):
    """Whether one goal row (predicate, a, b) holds in one world (scalar bool)."""
    pred, a, b = goal[0], goal[1], goal[2]
    drawer = d.qpos[index.drawer_qpos]
    knob = d.qpos[index.knob_qpos]
    values = jnp.stack([
        jnp.array(True),
        _rests_on(a, b, EDGE, m, d, index),
        _rests_on(a, b, WALL, m, d, index),
        drawer > DRAWER_OPEN,
        drawer < DRAWER_CLOSED,
        knob > KNOB_ON,
        knob < KNOB_OFF,
    ])
    return values[pred]


def all_goals_hold(goals, m, d, index: scene.SceneIndex):
    """Conjunction of goal rows [K,3] at the same instant (LIBERO's success)."""
    return jnp.all(jnp.stack([goal_holds(goals[k], m, d, index) for k in range(goals.shape[0])]))

"""LIBERO's goal predicates in JAX, evaluated per world from MJX data on `layout`'s goal rows.

On(a, b object): LIBERO's test: a above b, touching (a's bottom within 1.5 cm of b's top surface),
                 centres within 3 cm in xy; and a free (not held) and nearly still (< 5 cm/s).
In(a, region) and On(a, region): a's bottom centre inside the region's box, in the owner's body frame
                 (a drawer, a compartment, the stove's cook region, a table region from the BDDL
                 ranges), within 1.5 cm of the region's floor; free and still (LIBERO: contact + inside).
Open / Close (TurnOn / TurnOff): the articulation's joint beyond its open threshold / within its
                 closed one (fixtures.py; LIBERO's ranges).
Rows of kind GOAL_NONE hold (padding); a task succeeds when every row that is one of LIBERO's goals
holds at the same step (rows the expert adds, like opening a drawer, do not count).
"""

from __future__ import annotations

import jax.numpy as jnp

from geovla_jax.sim import layout

Z_TOL = 0.015          # m, bottom of a vs the surface it rests on
ON_XY = 0.03           # m, LIBERO's On: xy distance of the two centres
STILL = 0.05           # m/s


def object_body(index, task, o):
    """Body id of object instance `o` in this world: its slot if it rides in one, else its static body."""
    slot = task.obj_slot[o]
    return jnp.where(slot >= 0, jnp.asarray(index.slot_body)[jnp.maximum(slot, 0)],
                     jnp.asarray(index.object_body)[o])


def held(d, index):
    """[F] whether each slot object is welded to the hand."""
    return d.eq_active[jnp.asarray(index.slot_eq)]


def goal_holds(g, task, d, index, arts):
    """Whether goal row g holds in one world (scalar bool)."""
    kind, k = task.goal_kind[g], task.goal_slot[g]
    body_a = jnp.asarray(index.slot_body)[k]
    pa = d.xpos[body_a]
    dof = jnp.asarray(index.slot_dof)[k]
    still = jnp.linalg.norm(jnp.stack([d.qvel[dof], d.qvel[dof + 1], d.qvel[dof + 2]])) < STILL
    settled = ~held(d, index)[k] & still

    b = task.goal_obj[g]
    pb = d.xpos[object_body(index, task, b)]
    on = ((jnp.linalg.norm(pa[:2] - pb[:2]) < ON_XY) & (jnp.abs(pa[2] - pb[2] - task.obj_top[b]) < Z_TOL)
          & (pa[2] > pb[2]))

    body = task.goal_body[g]
    local = d.xmat[body].T @ (pa - d.xpos[body])
    inside = (jnp.all(jnp.abs(local[:2] - task.goal_centre[g]) <= task.goal_half[g])
              & (jnp.abs(local[2] - task.goal_floor[g]) < Z_TOL))

    art = task.goal_art[g]                    # `arts`: env.Core.arts (one inert row if there are none)
    q = d.qpos[jnp.asarray(arts.qpos)[art]]
    is_open = q > jnp.asarray(arts.open_above)[art]
    is_closed = q < jnp.asarray(arts.closed_below)[art]
    values = jnp.stack([jnp.array(True), on & settled, inside & settled, is_open, is_closed])
    return values[kind]


def all_goals_hold(task, d, index, arts):
    """Conjunction of the goal rows at the same instant (LIBERO's success)."""
    rows = [goal_holds(g, task, d, index, arts) | ~task.goal_is_goal[g]
            for g in range(task.goal_kind.shape[0])]
    return jnp.all(jnp.stack(rows))


KINDS = {"none": layout.GOAL_NONE, "on": layout.GOAL_ON, "in": layout.GOAL_IN, "open": layout.GOAL_OPEN,
         "close": layout.GOAL_CLOSE}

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


HOLD_MARGIN = 0.015               # m around an object's box within which the Panda's grip site may hold it
SQUEEZE = 0.002                   # m the finger servos' targets lie past the fingers when they press on something
EMPTY_GAP = 0.004                 # m: fingers closer than this hold nothing


def slot_tops(task):
    """[F] height of each slot object's highest box above its origin."""
    return jnp.max(task.slot_pos[..., 2] + task.slot_size[..., 2], axis=-1)


def held(d, index, task):
    """[F] whether each slot object is held: welded to the hand, or (Panda) squeezed between the fingers.

    The Panda holds by friction, so held is a state test: both finger servos pushing past the fingers'
    positions (blocked by something), the fingers not closed on air, and the grip site inside the
    object's box (its footprint and height, HOLD_MARGIN around them; a rim grasp's site is on a wall)."""
    rob = index.robot
    if rob is None:
        return d.eq_active[jnp.asarray(index.slot_eq)]
    q = d.qpos[jnp.asarray(rob.finger_qpos)]
    target = d.ctrl[jnp.asarray(rob.finger_act)]
    squeezing = (q[0] - target[0] > SQUEEZE) & (target[1] - q[1] > SQUEEZE) & (q[0] - q[1] > EMPTY_GAP)
    site = d.site_xpos[rob.site]
    sb = jnp.asarray(index.slot_body)
    local = jnp.einsum("kji,kj->ki", d.xmat[sb], site - d.xpos[sb])          # site in each object's frame
    half = task.slot_size[:, 0, :2]                                          # part 0: the footprint
    top = slot_tops(task)
    inside = (jnp.all(jnp.abs(local[:, :2]) < half + HOLD_MARGIN, axis=-1)
              & (local[:, 2] > -HOLD_MARGIN) & (local[:, 2] < top + HOLD_MARGIN))
    return squeezing & inside


def goal_holds(g, task, d, index, arts):
    """Whether goal row g holds in one world (scalar bool)."""
    kind, k = task.goal_kind[g], task.goal_slot[g]
    body_a = jnp.asarray(index.slot_body)[k]
    pa = d.xpos[body_a]
    dof = jnp.asarray(index.slot_dof)[k]
    still = jnp.linalg.norm(jnp.stack([d.qvel[dof], d.qvel[dof + 1], d.qvel[dof + 2]])) < STILL
    settled = ~held(d, index, task)[k] & still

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

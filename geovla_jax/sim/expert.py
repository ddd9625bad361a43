"""Scripted expert: waypoints turned into delta end-effector actions, generic over LIBERO's goal rows.

Each goal row (in `layout.expert_order`) is one stage; a stage runs ten phases whose waypoints are read
from the simulator state every step (so it reacts to where things really are):
  0 above the grasp point at travel height, gripper open     5 down to the pre-place point
  1 down to the grasp point                                   6 into the place point
  2 close and wait                                            7 open and wait
  3 lift (pick-and-place) / pull, push or turn (articulation) 8 back to the pre-place point
  4 carry above the pre-place point, turning the object       9 up to travel height -> next stage
    to the destination's orientation
The pre-place point is 4 cm above the place point, or in front of the fixture for regions reached
from the front (inside the microwave, under a shelf board); phases 4-6 are skipped for articulations.
Grasp points: a slot object's (its category's), a drawer or door handle, the knob's lever tip. Travel
height clears the tallest static thing in the scene with the carried object. A grasp that did not
take (or an object lost on the way) sends the stage back to phase 0; a stage whose row already holds
is skipped, and after the last stage a row that does not hold is done again. Diversity comes from
per-episode noise (travel height, grasp offset, orientation wobble) and Gaussian action noise, all
drawn from the expert's rng.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.shared import compiling
from geovla_jax.sim import action_frames, layout, panda, per_scene, predicates
from geovla_jax.sim.env import ACTION_SCALE, Core, EnvState

WAIT = 3                   # control steps to hold while the gripper closes / opens
TOL_COARSE, TOL_FINE = 0.012, 0.006
HOVER = 0.04               # m above the place point before the last descent
FRONT_CLEAR = 0.28         # m from the place point along the fixture's front, for front-reached regions
DROP = 0.008               # m: objects are released this far above their surface
CLEAR = 0.04               # m between a carried object's bottom and the tallest static thing
OPEN_MARGIN = 0.03         # joint units past the open threshold the expert aims for (m or rad)
TURN_STEP = 0.35           # rad a hinge waypoint leads the handle by (at most 6 cm of arc)
N_PHASES = 10
RETRY_AFTER = 8            # idle steps after the last stage before a row that does not hold is redone


@flax.struct.dataclass
class ExpertState:
    stage: jax.Array       # [N] index of the current goal row
    phase: jax.Array       # [N] 0..9
    counter: jax.Array     # [N] steps spent waiting in phases 2 / 7
    travel_z: jax.Array    # [N] base travel height
    offset: jax.Array      # [N, 3] grasp-point offset (noise)
    rot_bias: jax.Array    # [N, 3] roll/pitch/yaw wobble (noise)
    key: jax.Array         # [N, 2] per-world rng


def init(rng, n: int, noise: float = 1.0) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    return ExpertState(
        stage=jnp.zeros(n, jnp.int32), phase=jnp.zeros(n, jnp.int32), counter=jnp.zeros(n, jnp.int32),
        travel_z=0.22 + noise * jax.random.uniform(k1, (n,), maxval=0.03),
        offset=noise * jax.random.uniform(k2, (n, 3), minval=-0.003, maxval=0.003) * jnp.array([1, 1, 0.5]),
        rot_bias=noise * jax.random.uniform(k3, (n, 3), minval=-0.08, maxval=0.08),
        key=jax.random.split(k4, n))


def _yaw(xmat):
    return jnp.arctan2(xmat[1, 0], xmat[0, 0])


def _wrap(angle, period):
    return (angle + period / 2) % period - period / 2


def _rotate(v, axis, angle):
    """Rodrigues: v rotated by `angle` about the unit `axis`."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return v * c + jnp.cross(axis, v) * s + axis * jnp.dot(axis, v) * (1 - c)


# With the Panda (env robot="panda"): OSC_POSE moves the grip site ~1.2 cm per step under a full action
# (the hand: ~5 cm), so position errors are amplified (the goal leads the site; the controller's own
# damping keeps it from overshooting), the gripper's ramp takes 8 steps to close, and "pointing down" is
# roll = pi in our Euler angles (the site's z axis points down at LIBERO's init_qpos).
PANDA_GAIN = 2.5
PANDA_WAIT = 10
PANDA_ROLL = np.pi
HANDLE_STANDOFF = 0.022    # m in front of a handle where the Panda's grip site closes (pads clear the face)
HAND_CLEARANCE = 0.025     # m: an object may reach this far above the Panda's grip site before it meets the
                           # hand box (0.031 m above the site), so tall objects are grasped near their top


HAND_HALF = panda.HAND_BOX_HALF[:2]   # m: the Panda hand box's half extents along / across the fingers' travel
# _rim_wall lays that box's length along the wall, not along the travel (the hand's true footprint): on 12
# bowl episodes of libero_goal the true footprint chose walls that failed more often (8/12 against 11/12).
HAND_FLOOR = panda.GRIP_SITE_Z - panda.HAND_BOX_POS[2] - panda.HAND_BOX_HALF[2]   # m from the grip site up to
                                                                                 # the hand box's bottom (0.031)
FINGER_SPAN = (0.04, 0.066)  # m from the grip site along the travel: the open fingers' inner and outer faces
FINGER_HALF = 0.0105        # m: a finger's half width across the travel
FINGER_DEPTH = 0.0094       # m the fingertips reach below the grip site
RIM_CLEAR = 0.03            # m of clearance around the hand that counts as free


def _rim_wall(core: Core, data, task, k, points, normals, site_z):
    """Which of a walled object's four walls the Panda takes: the one nearest the base among those with
    RIM_CLEAR of room (a hand-sized strip along the wall, centred on it, from things that reach above the hand's
    bottom; the open fingers, on both sides of the wall, from things that reach above their tips); failing
    that, the one with the most room."""
    idx, X = core.index, len(core.spec.fixtures)
    bodies = jnp.concatenate([jnp.asarray(idx.fixture_body, jnp.int32).reshape(-1),
                              jnp.stack([predicates.object_body(idx, task, o) for o in range(task.obj_slot.shape[0])])])
    pos, mat = data.xpos[bodies], data.xmat[bodies]
    there = (task.ent_kind != layout.PLACE_ABSENT) & (jnp.arange(bodies.shape[0]) != X + task.slot_obj[k])
    top = pos[:, 2] + task.ent_height

    def room(along, across, floor):  # clearance from what reaches `floor` of points `along` the normal x `across`
        tangents = jnp.stack([-normals[:, 1], normals[:, 0]], -1)                     # [4, 2]
        samples = (points[:, None, None, :2] + along[None, :, None, None] * normals[:, None, None, :2]
                   + across[None, None, :, None] * tangents[:, None, None]).reshape(4, -1, 2)
        local = jnp.einsum("wsei,eij->wsej", samples[:, :, None] - pos[None, None, :, :2], mat[:, :2, :2])
        gap = jnp.linalg.norm(jnp.maximum(jnp.abs(local) - task.ent_half[None, None], 0.0), axis=-1)
        return jnp.min(jnp.where((there & (top > floor))[None, None], gap, jnp.inf), axis=(1, 2))   # [4]

    hand = room(jnp.array([-HAND_HALF[1], HAND_HALF[1]]), jnp.linspace(-HAND_HALF[0], HAND_HALF[0], 5),
                site_z + HAND_FLOOR - 0.01)
    fingers = room(jnp.array([-FINGER_SPAN[1], -FINGER_SPAN[0], FINGER_SPAN[0], FINGER_SPAN[1]]),
                   jnp.array([-FINGER_HALF, FINGER_HALF]), site_z - FINGER_DEPTH)
    clear = jnp.minimum(hand, fingers)
    base = jnp.linalg.norm(points[:, :2] - jnp.asarray(core.spec.base_pos[:2]), axis=-1)
    return jnp.argmax(10 * jnp.minimum(clear, RIM_CLEAR) - base)


WRIST_SOFT_LIMIT = 2.6      # rad: joint 7 (range +-2.897) is kept inside this when a turn has a choice


def _turn(delta, period, q7):
    """A yaw turn equivalent to `delta` modulo `period`: the smallest that leaves the Panda's last joint inside
    WRIST_SOFT_LIMIT (pointing down, a turn of the grip site by +d about the world z moves joint 7 by about -d),
    so a grasp or a carried object's alignment never drives the wrist into its stop. q7=None: the smallest."""
    delta = _wrap(delta, period)
    if q7 is None:
        return delta
    options = jnp.stack([delta, delta - period, delta + period])
    cost = jnp.abs(options) + 10.0 * jnp.maximum(jnp.abs(q7 - options) - WRIST_SOFT_LIMIT, 0.0)
    return options[jnp.argmin(cost)]


def _world_action(core: Core, data, task, es, noise_scale):
    idx, arts = core.index, core.arts
    q = data.qpos
    is_panda = core.is_panda
    if is_panda:
        ee, ee_rot = core.grip_site(data)
        ee_rpy = action_frames.euler_xyz(ee_rot)
    else:
        ee = q[idx.arm_qpos[:3]]
        ee_rpy = jnp.stack([q[idx.arm_qpos[5]], q[idx.arm_qpos[4]], q[idx.arm_qpos[3]]])
    wait = PANDA_WAIT if is_panda else WAIT
    n_goals = jnp.sum(task.goal_kind != layout.GOAL_NONE)
    # Closed loop over the rows: a stage whose row already holds is skipped when it starts, and once every
    # stage ran, a row that does not hold (a knob turned back, an object that fell) is done again.
    holds = jnp.stack([predicates.goal_holds(g, task, data, idx, arts) for g in range(task.goal_kind.shape[0])])
    holds = holds | (task.goal_kind == layout.GOAL_NONE)
    skip = (es.phase == 0) & (es.stage < n_goals) & holds[jnp.minimum(es.stage, holds.shape[0] - 1)]
    retry = (es.stage >= n_goals) & ~holds.all() & (es.counter >= RETRY_AFTER)
    es = es.replace(stage=jnp.where(retry, jnp.argmin(holds), es.stage + skip),
                    counter=jnp.where(retry, 0, es.counter))
    done = es.stage >= n_goals
    g = jnp.minimum(es.stage, task.goal_kind.shape[0] - 1)
    kind = task.goal_kind[g]
    is_pick = (kind == layout.GOAL_ON) | (kind == layout.GOAL_IN)

    # --- the slot object of a pick-and-place goal
    k = task.goal_slot[g]
    sbody = jnp.asarray(idx.slot_body)[k]
    obj_pos, obj_mat = data.xpos[sbody], data.xmat[sbody]
    held = predicates.held(data, idx, task)[k]
    grasp_local = task.slot_grasp[k]
    if is_panda:
        top = predicates.slot_tops(task)[k]
        grasp_local = grasp_local.at[2].set(jnp.maximum(grasp_local[2], top - HAND_CLEARANCE))
    grasp = obj_pos + obj_mat @ grasp_local + es.offset
    rim = task.slot_rim[k]
    use_rim = jnp.array(False)
    rim_yaw = jnp.array(0.0)
    if is_panda:   # a walled object (a bowl is wider than the fingers open): straddle one of its walls
        walls = jnp.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
        points = obj_pos + (walls * jnp.stack([rim[0], rim[0], rim[1], rim[1]])[:, None]) @ obj_mat.T
        w = _rim_wall(core, data, task, k, points, walls @ obj_mat.T, grasp[2])
        normal = obj_mat @ walls[w]
        use_rim = rim[0] > 0
        grasp = jnp.where(use_rim, points[w] + obj_mat[:, 2] * task.slot_grasp[k][2] + es.offset, grasp)
        rim_yaw = jnp.arctan2(normal[1], normal[0])        # the fingers close along the wall's normal

    # --- its destination: on an object, or a region of a body (table: the world body)
    b = task.goal_obj[g]
    bbody = predicates.object_body(idx, task, b)
    rbody = task.goal_body[g]
    dbody = jnp.where(kind == layout.GOAL_ON, bbody, rbody)
    d_mat = data.xmat[dbody]
    place_local = jnp.where(kind == layout.GOAL_ON,
                            jnp.stack([task.goal_place[g, 0], 0.0, task.obj_top[b]]), task.goal_place[g])
    dest = data.xpos[dbody] + d_mat @ place_local
    # Hand relative to the object's origin: as held, or (once released) where its grasp point is.
    carry = jnp.where(held, ee - obj_pos, obj_mat @ grasp_local)
    place = dest + carry + jnp.array([0.0, 0.0, DROP])
    front = d_mat @ jnp.array([0.0, -1.0, 0.0])
    pre = jnp.where(task.goal_front[g], place + FRONT_CLEAR * front, place + jnp.array([0.0, 0.0, HOVER]))
    below = jnp.maximum(carry[2], 0.0)
    clear = task.clear_z + CLEAR
    travel_free = jnp.maximum(es.travel_z, clear)
    travel_held = jnp.maximum(es.travel_z, jnp.maximum(clear, dest[2] + HOVER) + below)
    travel = jnp.where(is_pick & (es.phase >= 3) & (es.phase <= 6), travel_held, travel_free)

    # --- an articulation goal
    a = task.goal_art[g]
    art = jax.tree.map(lambda v: jnp.asarray(v)[a], arts)
    abody = art.body
    handle = data.xpos[abody] + data.xmat[abody] @ art.handle
    aq = q[art.qpos]
    owner_mat = data.xmat[art.owner_body]
    axis = owner_mat @ art.axis
    opening = kind == layout.GOAL_OPEN
    aim = jnp.where(opening, jnp.minimum(art.open_above + OPEN_MARGIN, art.hi - 0.005), art.lo - 0.03)
    slide_wp = handle + axis * jnp.clip(aim - aq, -0.05, 0.05)
    anchor = data.xpos[abody]
    radius = jnp.maximum(jnp.linalg.norm((handle - anchor) - axis * jnp.dot(handle - anchor, axis)), 1e-3)
    turn = jnp.clip(aim - aq, -TURN_STEP, TURN_STEP)
    turn = jnp.clip(turn, -0.06 / radius, 0.06 / radius)
    hinge_wp = anchor + _rotate(handle - anchor, axis, turn)
    manip_wp = jnp.where(art.slide, slide_wp, hinge_wp)
    if is_panda:
        # The Panda's fingers collide: reach a handle from HANDLE_STANDOFF in front of it (the connect that
        # holds it keeps that offset, env.py), and move the site by where the handle should go next.
        handle_reach = handle + HANDLE_STANDOFF * (owner_mat @ jnp.array([0.0, -1.0, 0.0]))
        manip_wp = ee + (manip_wp - handle)
    else:
        handle_reach = handle
    manip_done = jnp.where(opening, aq > art.open_above, aq < art.closed_below)
    art_held = data.eq_active[art.eq] if len(idx.art_eq) else jnp.array(False)

    # --- waypoints per phase
    target = jnp.where(is_pick, grasp, handle_reach)
    above = lambda p, z: jnp.concatenate([p[:2], z[None]])  # noqa: E731
    lift = above(ee, travel)
    retreat = jnp.where(is_pick, pre, handle_reach + jnp.array([0.0, 0.0, 0.06]))
    stay = lambda p: jnp.where(is_pick, p, ee)  # noqa: E731  (phases 4-6 are pick-and-place only)
    wps = jnp.stack([above(target, travel), target, target, jnp.where(is_pick, lift, manip_wp),
                     stay(above(pre, travel)), stay(pre), stay(place), jnp.where(is_pick, place, ee), retreat, lift])
    wp = wps[es.phase]
    err = wp - ee
    dist = jnp.linalg.norm(err)
    xy_err = jnp.linalg.norm(err[:2])

    # --- orientation: fingers across the object / handle, then the object turned to its destination
    obj_yaw = _yaw(obj_mat)
    grip_yaw = jnp.where(is_pick, obj_yaw, _yaw(owner_mat))
    # With the Panda, a drawer's handle is taken with the fingers closing along the drawer's front (both pads
    # in front of it), a walled object's with them closing across its wall.
    along_front = ~is_pick & art.slide & is_panda
    q7 = q[idx.robot.arm_qpos[6]] if is_panda else None
    half = task.slot_size[k, 0, :2]
    square = (jnp.abs(half[0] - half[1]) < 0.002) & is_panda
    # The Panda's fingers travel along its grip site's x (in yaw): an oblong object is taken across its narrow
    # side (the footprint's y: x is the long axis, objects.py), a square one either way; the hand's wider
    # opening takes either side.
    narrow = is_pick & is_panda & ~square
    grip_goal = ee_rpy[2] + jnp.where(is_pick & use_rim, _turn(rim_yaw - ee_rpy[2], np.pi, q7),
                                      jnp.where(along_front, _turn(grip_yaw - ee_rpy[2], np.pi, q7),
                                                jnp.where(narrow, _turn(grip_yaw + np.pi / 2 - ee_rpy[2], np.pi, q7),
                                                          _turn(grip_yaw - ee_rpy[2], np.pi / 2, q7))))
    d_yaw = _yaw(d_mat)
    # With the Panda, a square footprint (a bowl, a can) is aligned modulo a quarter turn (it looks the same),
    # which keeps the wrist's turns short; the hand keeps its half-turn alignment (its reports were made so).
    align_goal = ee_rpy[2] + jnp.where(square, _turn(d_yaw - obj_yaw, np.pi / 2, q7), _turn(d_yaw - obj_yaw, np.pi, q7))
    carrying = is_pick & (es.phase >= 3) & (es.phase <= 6)
    yaw_goal = jnp.where(es.phase <= 2, grip_goal + es.rot_bias[2], jnp.where(carrying, align_goal, ee_rpy[2]))
    rot_goal = jnp.stack([es.rot_bias[0] + (PANDA_ROLL if is_panda else 0.0), es.rot_bias[1], yaw_goal])
    rot_err = _wrap(rot_goal - ee_rpy, 2 * np.pi)

    waiting = (es.phase == 2) | (es.phase == 7)
    phase_done = jnp.stack([
        (xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.15),
        dist < TOL_FINE,
        es.counter >= wait,
        jnp.where(is_pick, ee[2] > travel - 0.02, manip_done),
        ~is_pick | ((xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.1)),
        ~is_pick | (dist < TOL_COARSE),
        ~is_pick | (dist < TOL_FINE),
        es.counter >= wait,
        dist < TOL_COARSE,
        ee[2] > travel - 0.03,
    ])[es.phase]
    gripper = jnp.where((es.phase >= 2) & (es.phase <= 6), 1.0, -1.0)

    key, k_noise = jax.random.split(es.key)
    fine = (es.phase == 1) | (es.phase == 6) | waiting
    noise = jax.random.normal(k_noise, (6,)) * noise_scale * jnp.where(fine, 0.02, 0.08)
    trans = jnp.clip(err / ACTION_SCALE[:3] * (PANDA_GAIN if is_panda else 1.0), -1, 1)
    rot = jnp.clip(rot_err / ACTION_SCALE[3:], -1, 1)
    action = jnp.concatenate([trans, rot]) + noise
    action = jnp.where(waiting, action * jnp.array([1, 1, 1, 0, 0, 0]), action)
    action = jnp.concatenate([jnp.clip(action, -1, 1), gripper[None]])
    action = jnp.where(done, jnp.concatenate([jnp.zeros(6), jnp.array([-1.0])]), action)

    next_phase = jnp.where(phase_done, es.phase + 1, es.phase)
    lost = (es.phase >= 3) & (es.phase <= 6) & ~jnp.where(is_pick, held, art_held)
    next_phase = jnp.where(lost, 0, next_phase)
    stage_done = phase_done & (es.phase == N_PHASES - 1)
    new = es.replace(
        stage=jnp.where(stage_done & ~done, es.stage + 1, es.stage),
        phase=jnp.where(stage_done, 0, next_phase),
        counter=jnp.where((waiting & ~phase_done) | done, es.counter + 1, 0),
        key=key)
    return action.astype(jnp.float32), new


@per_scene.cache
def policy(core: Core, noise_scale: float = 1.0):
    """Jitted (EnvState, ExpertState) -> (actions [N, 7], ExpertState) of one scene, built once per
    (core, noise_scale) and released with the compiled scene (see per_scene.cache)."""
    def act(state: EnvState, es: ExpertState):
        per_world = jax.vmap(lambda d, t, e: _world_action(core, d, t, e, noise_scale))
        return per_world(state.data, state.task, es)
    return compiling.jit(act)


def run(env, task_ids, init_ids, rng, *, max_steps: int | None = None, observe: bool = False,
        variation=None, noise_scale: float = 1.0, on_step=None):
    """Roll the expert out in a batch (one scene) until every world succeeded or `max_steps` passed.

    Returns dict: success bool [N], length int [N] (steps up to and including the first success),
    and with observe=True also `observations` (list over steps of numpy obs dicts) and `actions`
    (numpy [steps, N, 7]); observations[t] is what the policy saw before actions[t].
    """
    k_reset, k_expert = jax.random.split(rng)
    state = env.reset(k_reset, task_ids, init_ids, variation=variation)
    n = len(np.asarray(task_ids))
    es = init(k_expert, n, noise_scale)
    act = policy(env.core_of(state.scene), noise_scale)
    max_steps = max_steps or env.max_steps()
    success = np.zeros(n, bool)
    length = np.full(n, max_steps, np.int32)
    observations, actions = [], []
    for t in range(max_steps):
        if observe:
            observations.append(jax.device_get(env.observe(state)))
        action, es = act(state, es)
        state = env.step(state, action)
        if observe:
            actions.append(np.asarray(action))
        ok = np.asarray(env.success(state))
        newly = ok & ~success
        length[newly] = t + 1
        success |= ok
        if on_step is not None:
            on_step(t)
        if success.all():
            break
    out = dict(success=success, length=length, state=state)
    if observe:
        out.update(observations=observations, actions=np.stack(actions))
    return out

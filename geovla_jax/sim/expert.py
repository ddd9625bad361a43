"""Scripted expert: waypoints turned into delta end-effector actions, generic over goal predicates.

Each goal row of a task is one stage; a stage runs eight phases whose waypoints are read from the
simulator state every step (so it reacts to where things really are):
  0 above the grasp point at travel height, gripper open    4 carry above the destination (pick/place)
  1 down to the grasp point                                  5 down to the release height (pick/place)
  2 close and wait                                           6 open and wait
  3 lift (pick/place) / pull-push the drawer / turn the knob 7 back up to travel height -> next stage
Grasp points: an object's centre, the drawer handle, the knob lever tip. Phases 4-5 are skipped for the
drawer and the knob. Diversity comes from per-episode noise (travel height, grasp offset, orientation
wobble) and Gaussian action noise, all drawn from the expert's rng.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.sim import predicates
from geovla_jax.sim.env import ACTION_SCALE, Core, EnvState

PRED = predicates.PRED
WAIT = 3                   # control steps to hold while the gripper closes / opens
TOL_COARSE, TOL_FINE = 0.012, 0.006
DRAWER_GOAL = {"open": 0.16, "close": 0.0}
KNOB_GOAL = {"turn_on": 1.45, "turn_off": 0.1}
KNOB_STEP = 0.35           # rad the lever waypoint leads the lever by


@flax.struct.dataclass
class ExpertState:
    stage: jax.Array       # [N] index of the current goal row
    phase: jax.Array       # [N] 0..7
    counter: jax.Array     # [N] steps spent waiting in phases 2 / 6
    travel_z: jax.Array    # [N] travel height
    offset: jax.Array      # [N, 3] grasp-point offset (noise)
    rot_bias: jax.Array    # [N, 3] roll/pitch/yaw wobble (noise)
    key: jax.Array         # [N, 2] per-world rng


def init(rng, n: int, noise: float = 1.0) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    return ExpertState(
        stage=jnp.zeros(n, jnp.int32), phase=jnp.zeros(n, jnp.int32), counter=jnp.zeros(n, jnp.int32),
        travel_z=0.27 + noise * jax.random.uniform(k1, (n,), maxval=0.03),
        offset=noise * jax.random.uniform(k2, (n, 3), minval=-0.003, maxval=0.003) * jnp.array([1, 1, 0.5]),
        rot_bias=noise * jax.random.uniform(k3, (n, 3), minval=-0.08, maxval=0.08),
        key=jax.random.split(k4, n))


def _yaw_of(quat):
    w, x, y, z = quat
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(angle, period):
    return (angle + period / 2) % period - period / 2


def _world_action(core: Core, data, sizes, rgba, goals, es, noise_scale):
    idx = core.index
    q = data.qpos
    ee = q[idx.arm_qpos[:3]]
    ee_rpy = jnp.stack([q[idx.arm_qpos[5]], q[idx.arm_qpos[4]], q[idx.arm_qpos[3]]])
    n_goals = jnp.sum(goals[:, 0] != PRED["none"])
    done = es.stage >= n_goals
    goal = goals[jnp.minimum(es.stage, goals.shape[0] - 1)]
    pred, a, b = goal[0], goal[1], goal[2]
    is_pick = (pred == PRED["on"]) | (pred == PRED["in"])
    is_drawer = (pred == PRED["open"]) | (pred == PRED["close"])

    m = core.world_model(sizes, rgba)
    xy, top, bottom, _ = predicates.entity_geometry(m, data, idx)
    grasp = core.grasp_points(q)                                   # [5,3]
    slot = jnp.where(is_pick, jnp.clip(a, 0, 2), jnp.where(is_drawer, 3, 4))
    target = grasp[slot] + jnp.where(is_pick, es.offset, 0.0)
    zt = es.travel_z

    # Manipulation waypoint of phase 3.
    drawer_q, knob_q = q[idx.drawer_qpos], q[idx.knob_qpos]
    drawer_goal = jnp.where(pred == PRED["open"], DRAWER_GOAL["open"], DRAWER_GOAL["close"])
    drawer_wp = grasp[3] + jnp.array([1.0, 0.0, 0.0]) * (drawer_goal - drawer_q)
    knob_dir = jnp.where(pred == PRED["turn_on"], 1.0, -1.0)
    knob_goal = jnp.where(pred == PRED["turn_on"], KNOB_GOAL["turn_on"], KNOB_GOAL["turn_off"])
    centre = grasp[4] - jnp.stack([jnp.cos(knob_q), jnp.sin(knob_q), 0.0]) * 0.055
    ang = knob_q + knob_dir * KNOB_STEP
    knob_wp = centre + jnp.stack([jnp.cos(ang) * 0.055, jnp.sin(ang) * 0.055, 0.0])
    lift_wp = jnp.concatenate([ee[:2], zt[None]])
    manip_wp = jnp.where(is_pick, lift_wp, jnp.where(is_drawer, drawer_wp, knob_wp))
    manip_done = jnp.where(is_pick, ee[2] > zt - 0.02,
                           jnp.where(is_drawer, jnp.abs(drawer_q - drawer_goal) < 0.01,
                                     knob_dir * (knob_q - knob_goal) > 0))

    half_a = 0.5 * (top[a] - bottom[a])
    place = jnp.concatenate([xy[b], (top[b] + half_a + 0.006)[None]])
    above = lambda p: jnp.concatenate([p[:2], zt[None]])
    wps = jnp.stack([above(target), target, target, manip_wp, above(place), place,
                     jnp.where(is_pick, place, ee), lift_wp])
    wp = wps[es.phase]
    err = wp - ee
    dist = jnp.linalg.norm(err)
    xy_err = jnp.linalg.norm(err[:2])

    # Orientation: align yaw with a box's faces (mod 90 deg) when picking, else keep 0.
    obj_quat = jnp.stack([q[s + 3:s + 7] for s in idx.object_qpos])[jnp.clip(a, 0, 2)]
    obj_yaw = jnp.where(a == 2, 0.0, _wrap(_yaw_of(obj_quat), np.pi / 2))
    yaw_goal = jnp.where(is_pick & (es.phase <= 2), obj_yaw, ee_rpy[2])
    yaw_bias = jnp.where(is_pick & (es.phase <= 2), es.rot_bias[2], 0.0)
    rot_goal = jnp.stack([es.rot_bias[0], es.rot_bias[1], yaw_goal + yaw_bias])
    rot_err = _wrap(rot_goal - ee_rpy, 2 * np.pi)

    waiting = (es.phase == 2) | (es.phase == 6)
    phase_done = jnp.stack([
        (xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.15),
        dist < TOL_FINE,
        es.counter >= WAIT,
        manip_done,
        ~is_pick | ((xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02)),
        ~is_pick | (dist < TOL_FINE),
        es.counter >= WAIT,
        ee[2] > zt - 0.03,
    ])[es.phase]
    gripper = jnp.where((es.phase >= 2) & (es.phase <= 5), 1.0, -1.0)

    key, k_noise = jax.random.split(es.key)
    fine = (es.phase == 1) | (es.phase == 5) | waiting
    noise = jax.random.normal(k_noise, (6,)) * noise_scale * jnp.where(fine, 0.02, 0.08)
    trans = jnp.clip(err / ACTION_SCALE[:3], -1, 1)
    rot = jnp.clip(rot_err / ACTION_SCALE[3:], -1, 1)
    action = jnp.concatenate([trans, rot]) + noise
    action = jnp.where(waiting, action * jnp.array([1, 1, 1, 0, 0, 0]), action)
    action = jnp.concatenate([jnp.clip(action, -1, 1), gripper[None]])
    action = jnp.where(done, jnp.concatenate([jnp.zeros(6), jnp.array([-1.0])]), action)

    next_phase = jnp.where(phase_done, es.phase + 1, es.phase)
    stage_done = phase_done & (es.phase == 7)
    new = es.replace(
        stage=jnp.where(stage_done & ~done, es.stage + 1, es.stage),
        phase=jnp.where(stage_done, 0, next_phase),
        counter=jnp.where(waiting & ~phase_done, es.counter + 1, 0),
        key=key)
    return action.astype(jnp.float32), new


@functools.lru_cache(maxsize=None)
def policy(core: Core, noise_scale: float = 1.0):
    """Jitted (EnvState, ExpertState) -> (actions [N, 7], ExpertState), shared per core."""
    def act(state: EnvState, es: ExpertState):
        per_world = jax.vmap(lambda d, s, c, g, e: _world_action(core, d, s, c, g, e, noise_scale))
        return per_world(state.data, state.sizes, state.rgba, state.goals, es)
    return jax.jit(act)


def run(env, task_ids, init_ids, rng, *, max_steps: int | None = None, observe: bool = False,
        variation=None, noise_scale: float = 1.0, on_step=None):
    """Roll the expert out in a batch until every world succeeded or `max_steps` (the suite's) passed.

    Returns dict: success bool [N], length int [N] (steps up to and including the first success),
    and with observe=True also `observations` (list over steps of numpy obs dicts) and `actions`
    (numpy [steps, N, 7]); observations[t] is what the policy saw before actions[t].
    """
    k_reset, k_expert = jax.random.split(rng)
    state = env.reset(k_reset, task_ids, init_ids, variation=variation)
    n = len(np.asarray(task_ids))
    es = init(k_expert, n, noise_scale)
    act = policy(env.core, noise_scale)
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

"""Each goal predicate fires on a hand-built state and not on its near misses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from geovla_jax.sim import env as sim_env
from geovla_jax.sim import predicates, scene

N = 8
P, E = predicates.PRED, predicates.ENTITY


@pytest.fixture(scope="module")
def setup():
    env = sim_env.make_env("libero_goal", image_size=32)
    core = env.core
    state = env.reset(jax.random.PRNGKey(0), np.full(N, 2), np.arange(N))

    @jax.jit
    def holds(state, qpos, qvel, eq_active, goals):
        def one(data, sizes, rgba, q, v, eq, g):
            mw = core.world_model(sizes, rgba)
            d = mjx.kinematics(mw, data.replace(qpos=q, qvel=v, eq_active=eq))
            return predicates.goal_holds(g, mw, d, core.index)
        return jax.vmap(one)(state.data, state.sizes, state.rgba, qpos, qvel, eq_active, goals)

    return env, state, holds


def _evaluate(setup, cases):
    """cases: (edit(qpos, qvel, eq, mocap) -> None, goal row); returns bool per case (batched by N)."""
    env, state, holds = setup
    idx = env.core.index
    out = []
    for start in range(0, len(cases), N):
        chunk = cases[start:start + N]
        qpos = np.array(state.data.qpos)
        qvel = np.zeros_like(np.asarray(state.data.qvel))
        eq = np.zeros_like(np.asarray(state.data.eq_active))
        goals = np.zeros((N, 3), np.int32)
        mocap = np.asarray(state.data.mocap_pos)
        for w, (edit, goal) in enumerate(chunk):
            edit(qpos[w], qvel[w], eq[w], mocap[w], idx)
            goals[w] = goal
        res = np.asarray(holds(state, jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(eq), jnp.asarray(goals)))
        out.extend(res[:len(chunk)].tolist())
    return out


def _put(slot, xyz):
    def edit(q, v, eq, mocap, idx):
        a = idx.object_qpos[slot]
        q[a:a + 3] = xyz(mocap) if callable(xyz) else xyz
        q[a + 3:a + 7] = (1, 0, 0, 0)
    return edit


def _chain(*edits):
    def edit(*args):
        for e in edits:
            e(*args)
    return edit


def _plate(dx=0.0, dz=0.0):
    return lambda mocap: mocap[scene.MOCAP_BODIES.index("plate")] + np.array([dx, 0, 0.01 + 0.02 + dz])


def _bowl(dx=0.0):
    return lambda mocap: mocap[scene.MOCAP_BODIES.index("bowl")] + np.array([dx, 0, 0.01 + 0.022])


def _held(slot):
    return lambda q, v, eq, mocap, idx: eq.__setitem__(idx.grasp_eq[slot], True)


def _moving(slot):
    return lambda q, v, eq, mocap, idx: v.__setitem__(slice(idx.object_dof[slot], idx.object_dof[slot] + 1), 0.2)


def _joint(name, value):
    return lambda q, v, eq, mocap, idx: q.__setitem__(getattr(idx, f"{name}_qpos"), value)


ON_PLATE = (P["on"], E["obj0"], E["plate"])
IN_BOWL = (P["in"], E["obj2"], E["bowl"])
STACK = (P["on"], E["obj1"], E["obj0"])
CAB_X, CAB_Y = scene.CABINET_POS[:2]

CASES = {
    "on: resting on the plate": (_put(0, _plate()), ON_PLATE, True),
    "on: 7 cm off the plate centre (past its edge)": (_put(0, _plate(dx=0.07)), ON_PLATE, False),
    "on: hovering 3 cm above the plate": (_put(0, _plate(dz=0.03)), ON_PLATE, False),
    "on: still held by the gripper": (_chain(_put(0, _plate()), _held(0)), ON_PLATE, False),
    "on: still moving at 20 cm/s": (_chain(_put(0, _plate()), _moving(0)), ON_PLATE, False),
    "in: ball resting on the bowl floor": (_put(2, _bowl()), IN_BOWL, True),
    "in: ball over the bowl wall": (_put(2, _bowl(dx=0.05)), IN_BOWL, False),
    "on: cube stacked on the red cube": (_chain(_put(0, (0.1, 0.0, 0.02)), _put(1, (0.1, 0.0, 0.06))), STACK, True),
    "on: cube beside the red cube": (_chain(_put(0, (0.1, 0.0, 0.02)), _put(1, (0.13, 0.0, 0.06))), STACK, False),
    "on: top of the cabinet": (_put(0, (CAB_X, CAB_Y, 0.2)), (P["on"], E["obj0"], E["cabinet"]), True),
    "on: against the cabinet's front, on the table": (_put(0, (CAB_X + 0.1, CAB_Y, 0.02)),
                                                      (P["on"], E["obj0"], E["cabinet"]), False),
    "in: cube in the open drawer": (_chain(_joint("drawer", 0.16), _put(0, (CAB_X + 0.16, CAB_Y, 0.055))),
                                    (P["in"], E["obj0"], E["drawer"]), True),
    "in: cube where the drawer was before it closed": (
        _chain(_joint("drawer", 0.0), _put(0, (CAB_X + 0.16, CAB_Y, 0.055))), (P["in"], E["obj0"], E["drawer"]), False),
    "open: drawer at 13 cm": (_joint("drawer", 0.13), (P["open"], E["drawer"], 0), True),
    "open: drawer at 11 cm": (_joint("drawer", 0.11), (P["open"], E["drawer"], 0), False),
    "close: drawer at 0.5 cm": (_joint("drawer", 0.005), (P["close"], E["drawer"], 0), True),
    "close: drawer at 2 cm": (_joint("drawer", 0.02), (P["close"], E["drawer"], 0), False),
    "turn_on: knob at 1.25 rad": (_joint("knob", 1.25), (P["turn_on"], E["knob"], 0), True),
    "turn_on: knob at 1.15 rad": (_joint("knob", 1.15), (P["turn_on"], E["knob"], 0), False),
    "turn_off: knob at 0.25 rad": (_joint("knob", 0.25), (P["turn_off"], E["knob"], 0), True),
    "turn_off: knob at 0.35 rad": (_joint("knob", 0.35), (P["turn_off"], E["knob"], 0), False),
}


def test_each_predicate_fires_on_its_state_and_not_on_near_misses(setup):
    names = list(CASES)
    got = _evaluate(setup, [CASES[k][:2] for k in names])
    wrong = [(k, g) for k, g in zip(names, got) if g != CASES[k][2]]
    assert not wrong, wrong


def test_success_is_the_conjunction_of_goals_and_false_at_reset(setup):
    env, state, _ = setup
    assert not np.asarray(env.success(state)).any()       # nothing is achieved by the initial states
    for task in env.tasks:
        assert len(task.goals) >= 1
    # A two-goal row set where one goal holds and one does not is not a success.
    g = np.asarray(state.goals).copy()
    g[:, 0] = (P["none"], 0, 0)
    g[:, 1] = (P["close"], E["drawer"], 0)                # the goal layout starts with the drawer closed
    assert np.asarray(env.success(state.replace(goals=jnp.asarray(g)))).all()
    g[:, 0] = (P["open"], E["drawer"], 0)
    assert not np.asarray(env.success(state.replace(goals=jnp.asarray(g)))).any()

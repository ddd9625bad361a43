"""The MJX environment is honest MuJoCo: its trajectories match CPU `mujoco.mj_step` on the same model."""

import jax
import mujoco
import numpy as np
import pytest

from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert, scene

N = 8           # every sim test uses this batch size, so the jitted functions compile once per session
POS_TOL = 1e-3  # m: end-effector and object positions, MJX (float32) vs CPU MuJoCo (float64), 3 s incl. a landing
QPOS_TOL = 5e-3  # any qpos entry: the landing cube's quaternion differs most (float32 vs float64 contacts)


@pytest.fixture(scope="module")
def goal_env():
    return sim_env.make_env("libero_goal", image_size=32)


def _cpu_copy(core, state, w):
    """The same world on CPU MuJoCo: per-world sizes/colours into the MjModel, state into MjData."""
    m = scene.load_model()
    m.opt.jacobian = core.model.opt.jacobian
    m.geom_size[core.index.resizable_geom] = np.asarray(state.sizes[w])
    m.geom_rgba[:] = np.asarray(state.rgba[w])
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos[w])
    d.mocap_pos[:] = np.asarray(state.data.mocap_pos[w])
    return m, d


def test_mjx_trajectory_with_grasp_and_contacts_matches_cpu_mj_step(goal_env):
    # Task 2 puts the red cube on the plate: a grasp constraint, a carried object, and a contact landing.
    state = goal_env.reset(jax.random.PRNGKey(0), np.full(N, 2), np.arange(N))
    es = expert.init(jax.random.PRNGKey(1), N)
    act = expert.policy(goal_env.core)
    worlds = [_cpu_copy(goal_env.core, state, w) for w in (0, 1)]
    grasped = False
    for _ in range(60):
        action, es = act(state, es)
        state = goal_env.step(state, action)
        for w, (m, d) in zip((0, 1), worlds):
            d.ctrl[:] = np.asarray(state.data.ctrl[w])            # the env's controller output this step
            d.eq_active[:] = np.asarray(state.data.eq_active[w])  # and its grasp toggle
            for _ in range(goal_env.core.substeps):
                mujoco.mj_step(m, d)
            q = np.asarray(state.data.qpos[w])
            np.testing.assert_allclose(q[:3], d.qpos[:3], atol=POS_TOL)
            obj = goal_env.core.index.object_qpos[0]
            np.testing.assert_allclose(q[obj:obj + 3], d.qpos[obj:obj + 3], atol=POS_TOL)
            np.testing.assert_allclose(q, d.qpos, atol=QPOS_TOL)
            grasped |= bool(d.eq_active[0])
    assert grasped, "the compared trajectory never grasped: it would not exercise the constraint"
    assert bool(np.asarray(goal_env.success(state))[0])


def test_zero_action_holds_the_gripper_still(goal_env):
    state = goal_env.reset(jax.random.PRNGKey(0), np.arange(N) % 10, np.arange(N))
    start = np.asarray(state.data.qpos)
    zero = np.zeros((N, 7), np.float32)
    zero[:, 6] = -1
    for _ in range(10):
        state = goal_env.step(state, zero)
    moved = np.abs(np.asarray(state.data.qpos)[:, :3] - start[:, :3]).max()
    assert moved < 2e-3


def test_action_moves_end_effector_by_at_most_5cm_per_step_along_the_commanded_axis(goal_env):
    state = goal_env.reset(jax.random.PRNGKey(0), np.arange(N) % 10, np.arange(N))
    before = np.asarray(goal_env.core.ee_state(state.data))
    action = np.zeros((N, 7), np.float32)
    action[:, 0] = 1.0      # +x at full scale
    action[:, 5] = -1.0     # -yaw at full scale
    state = goal_env.step(state, action)
    after = np.asarray(goal_env.core.ee_state(state.data))
    dx, dyaw = after[:, 0] - before[:, 0], after[:, 5] - before[:, 5]
    assert np.all(dx > 0.01) and np.all(dx <= 0.05 + 1e-6)
    assert np.all(dyaw < -0.05) and np.all(dyaw >= -0.5 - 1e-6)
    assert np.abs(after[:, 1:3] - before[:, 1:3]).max() < 5e-3      # y, z barely move

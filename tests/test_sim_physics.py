"""The MJX environment is honest MuJoCo: its trajectories match CPU `mujoco.mj_step` on the same model."""

import jax
import mujoco
import numpy as np
import pytest

from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert

N = 8           # every sim test uses this batch size, so the jitted functions compile once per session
POS_TOL = 1e-3  # m: end-effector, object and joint positions, MJX (float32) vs CPU MuJoCo (float64), 4 s
QPOS_TOL = 5e-3  # any qpos entry: a landing object's quaternion differs most (float32 vs float64 contacts)
BOWL_ON_PLATE, OPEN_MIDDLE_DRAWER = 8, 0       # libero_goal: a weld grasp and a landing; a handle and a slide


@pytest.fixture(scope="module")
def goal_env():
    return sim_env.make_env("libero_goal", image_size=32)


def test_mjx_trajectory_with_grasps_contacts_and_a_drawer_matches_cpu_mj_step(goal_env):
    tasks = np.array([BOWL_ON_PLATE, OPEN_MIDDLE_DRAWER] * (N // 2))
    state = goal_env.reset(jax.random.PRNGKey(0), tasks, np.arange(N))
    core = goal_env.core
    es = expert.init(jax.random.PRNGKey(1), N)
    act = expert.policy(core)
    worlds = [core.mujoco_copy(state, w) for w in (0, 1)]
    grasped, drawer = [False, False], core.index.art_qpos[core.index.art_names.index(("wooden_cabinet_1",
                                                                                       "middle_region"))]
    slot = core.index.slot_qpos[0]
    solved = np.zeros(N, bool)
    for _ in range(80):
        action, es = act(state, es)
        state = goal_env.step(state, action)
        for w, (m, d) in zip((0, 1), worlds):
            d.ctrl[:] = np.asarray(state.data.ctrl[w])            # the env's controller output this step
            d.eq_active[:] = np.asarray(state.data.eq_active[w])  # its grasp toggle
            m.eq_data[:] = np.asarray(state.model.eq_data[w])  # and the weld pose it wrote at the grasp
            for _ in range(core.substeps):
                mujoco.mj_step(m, d)
            q = np.asarray(state.data.qpos[w])
            np.testing.assert_allclose(q[:3], d.qpos[:3], atol=POS_TOL)
            np.testing.assert_allclose(q[slot:slot + 3], d.qpos[slot:slot + 3], atol=POS_TOL)
            np.testing.assert_allclose(q[drawer], d.qpos[drawer], atol=POS_TOL)
            np.testing.assert_allclose(q, d.qpos, atol=QPOS_TOL)
            grasped[w] |= bool(d.eq_active.any())
        solved |= np.asarray(goal_env.success(state))
    assert all(grasped), "a compared trajectory never grasped: it would not exercise the constraints"
    assert solved[0] and solved[1], "both compared episodes should get solved (bowl on the plate, drawer open)"


def test_zero_action_holds_the_gripper_and_the_scene_still(goal_env):
    state = goal_env.reset(jax.random.PRNGKey(0), np.arange(N) % 10, np.arange(N))
    start = np.asarray(state.data.qpos)
    zero = np.zeros((N, 7), np.float32)
    zero[:, 6] = -1
    for _ in range(10):
        state = goal_env.step(state, zero)
    q = np.asarray(state.data.qpos)
    assert np.abs(q[:, :3] - start[:, :3]).max() < 2e-3
    slot = goal_env.core.index.slot_qpos[0]
    assert np.abs(q[:, slot:slot + 3] - start[:, slot:slot + 3]).max() < 2e-3    # objects rest where placed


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

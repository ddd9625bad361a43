"""LIBERO's Panda in a LIBERO scene (env robot="panda"): friction grasps under OSC_POSE, our action convention
mapped to LIBERO's, observations in the robot's base frame."""

import json

import jax
import mujoco
import numpy as np
import pytest

from geovla_jax.libero import frames
from geovla_jax.sim import action_frames, arenas, env as env_lib, expert, predicates, scene

SUITE, TASK = "libero_object", 0          # pick a grocery item, place it in the basket (LIBERO's floor scene)
INITS = (0, 1)


@pytest.fixture(scope="module")
def rollout():
    env = env_lib.make_env(SUITE, image_size=32, robot="panda", wrist_camera=True)
    state = env.reset(jax.random.PRNGKey(0), [TASK] * len(INITS), list(INITS))
    core = env.core_of(state.scene)
    first, state0 = env.observe(state), state
    es = expert.init(jax.random.PRNGKey(1), len(INITS))
    act = expert.policy(core)
    held_lift = np.zeros(len(INITS))          # highest rise of the carried object while held, per world
    success = np.zeros(len(INITS), bool)
    slot = np.asarray(state.task.goal_slot[:, 0])
    body = core.index.slot_body[slot]
    z0 = np.asarray(state.data.xpos)[np.arange(len(INITS)), body, 2]
    held_fn = jax.jit(jax.vmap(lambda d, t: predicates.held(d, core.index, t)))
    for _ in range(env.max_steps()):
        action, es = act(state, es)
        state = env.step(state, action)
        held = np.asarray(held_fn(state.data, state.task))[np.arange(len(INITS)), slot]
        z = np.asarray(state.data.xpos)[np.arange(len(INITS)), body, 2]
        held_lift = np.maximum(held_lift, np.where(held, z - z0, 0.0))
        success |= np.asarray(env.success(state))
        if success.all():
            break
    return dict(env=env, core=core, first=first, state0=state0, success=success, held_lift=held_lift)


def test_expert_picks_and_places_by_friction_alone(rollout):
    core = rollout["core"]
    model = core.model
    welds = [i for i in range(model.neq) if model.eq_type[i] == 1]     # mjEQ_WELD
    assert not welds, "a Panda scene must hold slot objects by friction, not by weld constraints"
    assert rollout["success"].all(), rollout["success"]
    # The carried object rose with the closed fingers (well above anything the table could explain).
    assert (rollout["held_lift"] > 0.08).all(), rollout["held_lift"]


def test_a_solid_near_the_base_is_lifted_with_the_hand_leaning_out(rollout):
    """The soup can 0.26 m from the base (nearer than expert.TILT_REACH), square-on and turned: held upright
    over it, the wrist sits so near the shoulder that joint 4 comes to its folded limit and the descent stalls
    above the can (nothing was lifted before the lean). Leaning the hand about the fingers' travel sets the
    wrist out from the shoulder, and the can is taken and lifted."""
    env, core = rollout["env"], rollout["core"]
    idx, state = core.index, rollout["state0"]
    k = int(state.task.goal_slot[0, 0])
    a, body = int(idx.slot_qpos[k]), int(idx.slot_body[k])
    base = np.asarray(core.spec.base_pos)
    qpos = np.array(state.data.qpos)
    for w, (angle, yaw) in enumerate([(0.4, 0.0), (-0.4, 0.8)][:len(INITS)]):
        qpos[w, a:a + 2] = base[:2] + 0.26 * np.array([np.cos(angle), np.sin(angle)])
        qpos[w, a + 3:a + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    state = state.replace(data=state.data.replace(qpos=jax.numpy.asarray(qpos)))
    es, act = expert.init(jax.random.PRNGKey(1), len(INITS)), expert.policy(core)
    held_fn = jax.jit(jax.vmap(lambda d, t: predicates.held(d, idx, t)))
    z0, lift = np.asarray(state.data.xpos[:, body, 2]), np.zeros(len(INITS))
    for _ in range(70):
        action, es = act(state, es)
        state = env.step(state, action)
        held = np.asarray(held_fn(state.data, state.task))[:, k]
        lift = np.maximum(lift, np.where(held, np.asarray(state.data.xpos[:, body, 2]) - z0, 0.0))
    assert (lift > 0.1).all(), lift


def test_a_low_solid_hemmed_in_by_a_tall_neighbour_is_pushed_clear_then_lifted(rollout):
    """The butter (libero_object 6) with the basket's footprint set 1.2 cm inside the reach of the hand box, which is
    long along the fingers' travel, across the butter's narrow side; the basket is too wide for a slid or slanted
    pinch to escape it. The expert keeps the hand box off footprints (LIBERO's basket walls collide; here only its
    floor does), and where a tall neighbour stands so (the book beside the porcelain mug, libero_90 81-83) the hand
    box landed on its rim and the descent stalled. The Panda first pushes the butter away with its closed fingers,
    then takes and lifts it. In the second world the basket stands 6 cm farther off: nothing is pushed."""
    env, core = rollout["env"], rollout["core"]
    idx, m = core.index, core.model
    state = env.reset(jax.random.PRNGKey(0), [6, 6], [0, 1])
    k = int(state.task.goal_slot[0, 0])
    body = int(idx.slot_body[k])
    basket = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "basket_1")
    mocap = int(m.body_mocapid[basket])
    butter = np.asarray(state.data.xpos[:, body])
    # The butter lies long along x (its pinch closes along y); the hand box reaches 0.102 m along y from the grip
    # site, the basket's half depth is 0.085 m.
    assert np.allclose(np.asarray(state.data.xmat[:, body, 0, 0]), 1.0, atol=1e-3)
    mocap_pos = np.array(state.data.mocap_pos)
    for w, off in enumerate((0.102 + 0.085 - 0.012, 0.102 + 0.085 + 0.06)):
        mocap_pos[w, mocap, :2] = butter[w, :2] + np.array([0.0, off])
    state = state.replace(data=state.data.replace(mocap_pos=jax.numpy.asarray(mocap_pos)))
    hold = np.zeros((2, 7), np.float32)
    hold[:, 6] = -1.0
    state = env.step(state, hold)                    # poses of the moved basket before the expert looks
    es, act = expert.init(jax.random.PRNGKey(1), 2), expert.policy(core)
    held_fn = jax.jit(jax.vmap(lambda d, t: predicates.held(d, idx, t)))
    pushed, lift = np.zeros(2, bool), np.zeros(2)
    y0 = np.asarray(state.data.xpos[:, body, 1])
    moved_before_held = np.zeros(2)
    for _ in range(170):
        action, es = act(state, es)
        state = env.step(state, action)
        pushed |= np.asarray(es.nudge) > 0
        held = np.asarray(held_fn(state.data, state.task))[:, k]
        pos = np.asarray(state.data.xpos[:, body])
        lift = np.maximum(lift, np.where(held, pos[:, 2] - butter[:, 2], 0.0))
        moved_before_held = np.where(held | (lift > 0), moved_before_held, np.abs(pos[:, 1] - y0))
        if (lift > 0.1).all():
            break
    assert pushed.tolist() == [True, False], pushed
    assert moved_before_held[0] > 0.02, moved_before_held      # pushed away from the basket before the pinch
    assert (lift > 0.1).all(), lift


def test_the_microwave_door_is_pushed_shut_with_nothing_holding_its_handle():
    """libero_90 33 (close the microwave): pulled by its handle, 0.24 m from the hinge, the door stopped at 0.29 rad
    with the arm at full stretch. The Panda pushes it shut instead, the hand box's side on the door's face
    (which collides) halfway out to the handle, and the handle's connect never switches on."""
    env = env_lib.make_env("libero_90", image_size=32, robot="panda")
    state = env.reset(jax.random.PRNGKey(0), [33, 33], [0, 1])
    core = env.core_of(state.scene)
    eq, door_q = int(core.arts.eq[0]), int(core.arts.qpos[0])
    assert (np.asarray(state.data.qpos)[:, door_q] > 1.3).all()             # LIBERO's init: the door open
    es, act = expert.init(jax.random.PRNGKey(1), 2), expert.policy(core)
    success, connected = np.zeros(2, bool), np.zeros(2, bool)
    for _ in range(140):
        action, es = act(state, es)
        state = env.step(state, action)
        connected |= np.asarray(state.data.eq_active)[:, eq]
        success |= np.asarray(env.success(state))
        if success.all():
            break
    assert success.all() and not connected.any(), (success, connected)
    assert (np.asarray(state.data.qpos)[:, door_q] < core.arts.closed_below[0]).all()


def test_reset_matches_libero_and_observations_are_in_the_base_frame(rollout):
    core, obs = rollout["core"], rollout["first"]
    spec = core.spec
    problem = {t.record["problem"] for t in rollout["env"].tasks}.pop()
    assert spec.base_pos == arenas.arena_of(problem).base_pos
    # LIBERO's grip site after reset sits at link0 + (0.4515, 0, 0.2613) (robot_frames_probe.py); ours starts
    # there up to the joints' reset noise (+-0.02 rad each), pointing down.
    with open(arenas.FRAMES_PATH) as f:
        row = json.load(f)["problems"][problem]
    libero_site = np.subtract(row["grip_site_after_reset"]["pos_workspace"], row["link0"]["pos_workspace"])
    state = np.asarray(obs["state"])
    assert np.abs(state[:, :3] - libero_site).max() < 0.04, (state[:, :3], libero_site)
    rot = frames.euler_xyz_to_matrix(state[:, 3:6].astype(np.float64))
    assert (rot[:, 2, 2] < -0.98).all()                        # the site's z axis points down
    assert np.allclose(state[:, 6:], 0.020833, atol=1e-4)      # PandaGripper.init_qpos
    # camera -> base = (scene -> base) @ (camera -> scene): the base frame is link0's, a pure translation.
    cam_scene = np.asarray(core.cam.extrinsics(0.0))
    expected = cam_scene.copy()
    expected[:3, 3] -= np.asarray(spec.base_pos)
    assert np.allclose(np.asarray(obs["camera_extrinsics"]), expected, atol=1e-5)


def test_wrist_camera_rides_on_the_flange_and_looks_down(rollout):
    core, obs = rollout["core"], rollout["first"]
    cams = np.asarray(obs["wrist_camera_extrinsics"])                 # camera -> base, OpenCV axes
    assert (cams[:, 2, 2] < -0.9).all(), cams[:, :3, 2]               # optical axis (z) points down
    # 0.05 m along the flange's x from the flange origin, as LIBERO's robot0_eye_in_hand
    state = rollout["state0"]
    flange = core.index.body["panda/right_hand"]
    pos = np.asarray(state.data.xpos)[:, flange] - np.asarray(core.spec.base_pos)
    rot = np.asarray(state.data.xmat)[:, flange]
    assert np.allclose(cams[:, :3, 3], pos + rot[:, :, 0] * 0.05, atol=1e-5)
    # it sees the floor ~0.3 m below, nearer than anything the agentview camera sees
    wrist, agent = np.asarray(obs["wrist_depth"]), np.asarray(obs["depth"])
    assert 0.1 < np.median(wrist) < 0.45 < np.median(agent), (np.median(wrist), np.median(agent))
    assert obs["wrist_image"].shape == obs["image"].shape


def test_libero_action_map_matches_the_bridge():
    """The JAX map our Panda scenes apply equals libero/frames.py's (what the LIBERO bridge sends)."""
    rng = np.random.default_rng(0)
    fn = jax.jit(jax.vmap(action_frames.libero_action))
    rpy = rng.uniform([-np.pi, -1.2, -np.pi], [np.pi, 1.2, np.pi], (64, 3))
    rot = frames.euler_xyz_to_matrix(rpy)
    action = rng.uniform(-1, 1, (64, 7))
    ours = np.asarray(fn(action.astype(np.float32), rot.astype(np.float32)))
    ref = frames.libero_action(action, rot, np.eye(3))
    assert np.abs(ours - ref).max() < 2e-4, np.abs(ours - ref).max()


def test_scene_spec_rejects_an_unknown_robot():
    with pytest.raises(ValueError, match="robot"):
        scene.SceneSpec(name="x", table="table", fixtures=(), objects=(), slots=1, slot_parts=1, robot="ur5")

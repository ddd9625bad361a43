"""LIBERO's robot in MJX (sim/panda.py, sim/osc.py): the Panda's kinematics and its OSC_POSE controller against
robosuite 1.4's own (the side venv, as tests/test_libero_bridge.py runs it), and properties that need no
robosuite: the speed a full action gives, the torque limits, the finger ramp, a grasp held by friction.

One test model (the robot, the table plane, a 4 cm cube under the gripper) and one compiled control step
serve every test. The robosuite comparison runs tests/libero_side/panda_osc_probe.py once: FK at five joint
configurations and a 120-step rollout (10 steps of +0.5 then 10 of -0.5 on each of the six axes) from
LIBERO's initial configuration, the same actions through both controllers.
"""

import os
import subprocess

import numpy as np
import pytest
from robosuite_side import SIDE_PYTHON, needs_robosuite

HERE = os.path.dirname(os.path.abspath(__file__))
# measured (2026-12-18): 0.56 mm and 0.15 degrees at worst over the 120 steps; FK agrees to 1e-15 m
PARITY_MM, PARITY_DEG = 2.0, 0.5


def _angle_deg(a, b):
    """Angle of the rotation between rotation matrices a and b [..., 3, 3]."""
    c = (np.einsum("...ij,...ij->...", a, b) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def sim():
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from geovla_jax.sim import osc, panda

    m = panda.load_test_model(box=True)
    idx = panda.index(m)
    mx = mjx.put_model(m)
    step = osc.jit_control_step(idx)
    prepare = osc.jit(lambda d: (mjx.kinematics(mx, d), osc.init_state(mx, d, idx)))

    def reset(arm=panda.INIT_QPOS):
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(panda.initial_qpos(m, idx, arm), jnp.float32))
        return prepare(d)

    def site_in_base(d):
        """The grip site's pose in the robot base frame (the base is not rotated)."""
        return (np.asarray(d.site_xpos[idx.site]) - np.asarray(d.xpos[idx.base_body]),
                np.asarray(d.site_xmat[idx.site]).reshape(3, 3))

    def run(d, s, actions):
        """Step the actions; the grip-site poses (base frame) before and after each step."""
        pos, rot = [site_in_base(d)[0]], [site_in_base(d)[1]]
        for a in actions:
            d, s = step(mx, d, s, jnp.asarray(a, jnp.float32))
            p, r = site_in_base(d)
            pos.append(p)
            rot.append(r)
        return d, s, np.array(pos), np.array(rot)

    class Sim:
        pass
    out = Sim()
    out.__dict__.update(m=m, idx=idx, mx=mx, step=step, reset=reset, run=run, site_in_base=site_in_base, jax=jax)
    return out


def _axis_sweep():
    """10 steps of +0.5 then 10 of -0.5 on each of dx, dy, dz, dax, day, daz; the gripper opening."""
    actions = []
    for k in range(6):
        for sign in (1.0, -1.0):
            for _ in range(10):
                a = np.zeros(7)
                a[k], a[6] = 0.5 * sign, -1.0
                actions.append(a)
    return np.array(actions)


@pytest.fixture(scope="module")
def robosuite_run(tmp_path_factory):
    """robosuite's FK at five configurations and its OSC_POSE rollout of `_axis_sweep` from LIBERO's initial
    configuration (tests/libero_side/panda_osc_probe.py), with the inputs it was given."""
    from geovla_jax.libero.rerender import worker_env
    from geovla_jax.sim import panda

    assert SIDE_PYTHON and os.path.exists(SIDE_PYTHON), f"GEOVLA_ROBOSUITE_PYTHON={SIDE_PYTHON!r} does not exist"
    rng = np.random.default_rng(0)
    lo = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    hi = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    configs = np.concatenate([panda.INIT_QPOS[None], rng.uniform(mid - 0.8 * half, mid + 0.8 * half, (4, 7))])
    inputs = dict(start=panda.INIT_QPOS, actions=_axis_sweep(), configs=configs)
    tmp = tmp_path_factory.mktemp("panda_osc")
    np.savez(tmp / "in.npz", **inputs)
    proc = subprocess.run([SIDE_PYTHON, os.path.join(HERE, "libero_side", "panda_osc_probe.py"), str(tmp / "in.npz"),
                           str(tmp / "out.npz")], env=worker_env(""), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return inputs, dict(np.load(tmp / "out.npz"))


@needs_robosuite
def test_forward_kinematics_match_robosuites_grip_site(sim, robosuite_run):
    """Our Panda's grip site, at LIBERO's initial configuration and four random ones across the joint
    ranges, is where robosuite's is (base frame): within 1 mm and 0.5 degrees (it agrees to rounding)."""
    import mujoco

    inputs, rs = robosuite_run
    assert rs["timestep"] == pytest.approx(0.002)
    d = mujoco.MjData(sim.m)
    for k, q in enumerate(inputs["configs"]):
        from geovla_jax.sim import panda
        d.qpos[:] = panda.initial_qpos(sim.m, sim.idx, q)
        mujoco.mj_kinematics(sim.m, d)
        pos, rot = sim.site_in_base(d)
        assert np.linalg.norm(pos - rs["fk_pos"][k]) < 1e-3, (k, pos, rs["fk_pos"][k])
        assert _angle_deg(rot, rs["fk_rot"][k]) < 0.5, k
    # the configurations are spread: the site moves by tens of centimetres between them
    assert np.ptp(rs["fk_pos"], axis=0).max() > 0.3
    np.testing.assert_allclose(rs["finger_init"], [0.020833, -0.020833])


@needs_robosuite
def test_osc_rollout_matches_robosuites_controller(sim, robosuite_run):
    """The same 120 actions from the same state through robosuite's OSC_POSE on its Panda and through ours:
    the grip-site trajectories agree within PARITY_MM / PARITY_DEG at every step, the fingers within 1 mm,
    while the motion itself spans centimetres and tens of degrees (so agreement is not trivial)."""
    inputs, rs = robosuite_run
    d, s = sim.reset(inputs["start"])
    d, s, pos, rot = sim.run(d, s, inputs["actions"])
    err_mm = 1000 * np.linalg.norm(pos - rs["pos"], axis=1)
    err_deg = _angle_deg(rot, rs["rot"])
    assert err_mm.max() < PARITY_MM, (err_mm.max(), err_mm.argmax())
    assert err_deg.max() < PARITY_DEG, (err_deg.max(), err_deg.argmax())
    np.testing.assert_allclose(np.asarray(d.qpos[sim.idx.finger_qpos]), rs["fingers"][-1], atol=1e-3)
    assert np.ptp(rs["pos"], axis=0).max() > 0.04
    assert _angle_deg(rs["rot"], rs["rot"][:1]).max() > 20


def _ideal_steps(kp, a, steps, substeps=25, dt=0.002, scale=0.05):
    """Per-step displacement of a unit point mass under the OSC law (force kp e - 2 sqrt(kp) v) with the goal
    put `scale * a` ahead of it at the start of every step: what the decoupled task space would do."""
    x = v = 0.0
    out = []
    for _ in range(steps):
        goal, start = x + scale * a, x
        for _ in range(substeps):
            v += (kp * (goal - x) - 2 * np.sqrt(kp) * v) * dt
            x += v * dt
        out.append(x - start)
    return np.array(out)


def test_a_full_x_action_moves_the_grip_site_along_x_at_the_controllers_speed(sim):
    """a = +1 on x puts the goal 5 cm ahead at every step; the site moves +x at the speed kp 150 / critical
    damping give a decoupled unit mass under that goal rule (1.33 cm per 50 ms step once settled; the arm
    is ~10% slower: the nullspace pull, joint friction and air), with little motion on y, z and in
    orientation. The same rule with kp 300 would give 1.8 cm, with kp 75 1.0 cm."""
    d, s = sim.reset()
    a = np.zeros(7)
    a[0], a[6] = 1.0, -1.0
    d, s, pos, rot = sim.run(d, s, [a] * 12)
    dx = np.diff(pos[:, 0])
    ideal = _ideal_steps(150.0, 1.0, 12)
    assert np.all(dx > 0)
    np.testing.assert_allclose(dx[6:], ideal[6:], rtol=0.15)      # measured: 0.91-0.93 of ideal
    # off-axis: the goal restarts from the pose reached, so lag on z is never recovered (robosuite drifts
    # the same way: -9 mm on z over the sweep's 10 steps at +0.5); y stays put by symmetry
    assert abs(pos[-1, 1] - pos[0, 1]) < 1e-3 and abs(pos[-1, 2] - pos[0, 2]) < 0.03
    assert np.ptp(pos[:, 0]) > 5 * np.ptp(pos[:, 2])
    assert _angle_deg(rot[-1], rot[0]) < 2.0


def test_torques_stay_within_the_limits_and_reach_them(sim):
    """A hard rotation saturates the wrist (joints 6-7, +-12 N m): the applied torques never exceed the
    limits (the last substep of each step, and what MuJoCo applied), and some reach them."""
    d, s = sim.reset()
    limit = sim.idx.torque_limit
    peak = np.zeros(7)
    a = np.array([0, 0, 0, 1.0, 0, 1.0, -1.0])
    for _ in range(6):
        d, s = sim.step(sim.mx, d, s, a)
        tau = np.asarray(s.torque)
        np.testing.assert_allclose(np.asarray(d.qfrc_actuator[sim.idx.arm_dof]), tau, atol=1e-3)
        assert np.all(np.abs(tau) <= limit + 1e-4), tau
        peak = np.maximum(peak, np.abs(tau))
    assert np.any(np.isclose(peak[5:], 12.0, atol=1e-4)), peak


def test_the_finger_command_ramps_by_the_grip_actions_sign(sim):
    """The fingers' normalised command moves 0.01 per substep (0.25 per step) in the direction of the grip
    action's sign (+1 closes), stays at its clip, and holds when the grip action is 0."""
    d, s = sim.reset()
    lo, hi = sim.idx.finger_ctrlrange[:, 0], sim.idx.finger_ctrlrange[:, 1]

    def ctrl(g):
        return (lo + hi) / 2 + (hi - lo) / 2 * np.asarray(g)
    act = lambda g: np.array([0, 0, 0, 0, 0, 0, g], np.float32)  # noqa: E731
    d, s = sim.step(sim.mx, d, s, act(0.3))
    np.testing.assert_allclose(np.asarray(s.grip), [-0.25, 0.25], atol=1e-5)
    np.testing.assert_allclose(np.asarray(d.ctrl[sim.idx.finger_act]), ctrl([-0.25, 0.25]), atol=1e-6)
    d, s = sim.step(sim.mx, d, s, act(0.0))
    np.testing.assert_allclose(np.asarray(s.grip), [-0.25, 0.25], atol=1e-5)
    for _ in range(4):
        d, s = sim.step(sim.mx, d, s, act(1.0))
    np.testing.assert_allclose(np.asarray(s.grip), [-1.0, 1.0])
    np.testing.assert_allclose(np.asarray(d.ctrl[sim.idx.finger_act]), [0.0, 0.0], atol=1e-6)
    d, s = sim.step(sim.mx, d, s, act(-0.01))
    np.testing.assert_allclose(np.asarray(s.grip), [-0.75, 0.75], atol=1e-5)


def _reach(sim, d, s, target, grip, steps):
    """Proportional steps of the grip site toward `target` (world frame) with the gripper held at `grip`."""
    for _ in range(steps):
        err = target - np.asarray(d.site_xpos[sim.idx.site])
        a = np.concatenate([np.clip(err / 0.05 * 2, -1, 1), np.zeros(3), [grip]])
        d, s = sim.step(sim.mx, d, s, a)
    return d, s


def test_a_cube_is_lifted_by_finger_friction_and_stays_without_a_grasp(sim):
    """Down to the 4 cm cube with the gripper open, close, lift 10 cm: the cube rises with the hand, held
    between the pads (the fingers stop at its width); the same lift with the gripper open leaves it on
    the table."""
    from geovla_jax.sim import panda

    cube = sim.m.body("cube").id
    h = panda.BOX_HALF
    d, s = sim.reset()
    site0 = np.asarray(d.site_xpos[sim.idx.site])
    cube0 = np.asarray(d.xpos[cube])
    low = np.array([cube0[0], cube0[1], cube0[2] + 0.004])
    d, s = _reach(sim, d, s, low, -1.0, 24)
    at = np.asarray(d.site_xpos[sim.idx.site])
    assert np.linalg.norm(at - low) < 0.01, at
    assert np.asarray(d.xpos[cube])[2] == pytest.approx(h, abs=2e-3)      # not pushed into or off the table

    open_d, open_s = _reach(sim, d, s, low + [0, 0, 0.10], -1.0, 12)       # no grasp: the cube stays
    assert np.asarray(open_d.xpos[cube])[2] < h + 0.005

    d, s = _reach(sim, d, s, low, 1.0, 8)                                  # close on the cube
    fingers = np.asarray(d.qpos[sim.idx.finger_qpos])
    assert 0.012 < fingers[0] < 0.025 and -0.025 < fingers[1] < -0.012, fingers   # stopped by the cube
    d, s = _reach(sim, d, s, low + [0, 0, 0.10], 1.0, 12)
    lifted = np.asarray(d.xpos[cube])
    site = np.asarray(d.site_xpos[sim.idx.site])
    assert lifted[2] > h + 0.08, lifted
    assert np.linalg.norm(lifted[:2] - site[:2]) < 0.01
    assert site[2] > site0[2] - 0.2

"""LIBERO's arm controller in JAX: robosuite 1.4's OSC_POSE (operational-space control of the grip site) over
mjx.Data, with the PandaGripper's finger ramp (docs/architecture.md §8).

Per 20 Hz control step, the 7-D action a in [-1, 1] (dx, dy, dz, dax, day, daz, grip) sets a goal once,
from the pose at the start of the step (world frame):
    goal_pos = site_pos + 0.05 * a[:3]
    goal_rot = R(0.5 * a[3:6]) @ site_rot        (axis-angle premultiplied: a world-frame rotation)
and, as robosuite, the orientation goal is left as it was when all three rotation deltas are exactly 0.
Every substep then recomputes the torques from the current state with the goal fixed (robosuite calls
the controller once per MuJoCo step):
    F = kp (goal_pos - p) - kd v,  T = kp e_rot - kd w,   e_rot = 1/2 sum_i r_i x g_i   (columns of R, G)
    tau = Jp^T Lp F + Jr^T Lr T + qfrc_bias + N^T M (kn (q0 - q) - 2 sqrt(kn) qd)
with kp 150, kd = 2 sqrt(kp) (damping ratio 1), Lp = (Jp M^-1 Jp^T)^-1, Lr = (Jr M^-1 Jr^T)^-1 (position and
orientation uncoupled), the nullspace N = I - M^-1 J^T L J (L the full 6-D task inertia) pulling toward the
configuration q0 the controller started at with gain kn = 10, qfrc_bias MuJoCo's gravity + Coriolis
forces, and tau clipped to the torque limits. The grip action's sign moves the fingers' normalised command
0.01 per substep (clipped to [-1, 1]; +1 closes), mapped to each finger's control range.

Jacobians come from `mjx.jac`, the mass matrix from `mjx.full_m`; the small inverses are unrolled Cholesky
solves (no LAPACK call, which on CPU can deadlock XLA's thread pool when batched, see env.get_core). A
substep is MJX's step split at the actuation stage (fwd_position, fwd_velocity, then the torques, then
fwd_actuation, fwd_acceleration, the constraint solve and Euler), so each substep runs one forward pass.

    step = osc.jit_control_step(idx)                       # (model, data, state, action) -> (data, state)
    state = osc.init_state(mx, data, idx)                  # goal = current pose, q0 = current arm joints
    data, state = step(mx, data, state, action)
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from geovla_jax.shared import compiling
from geovla_jax.sim.panda import PandaIndex

SUBSTEPS = 25                      # 25 x 2 ms = one 20 Hz control step (robosuite's timing)


@dataclasses.dataclass(frozen=True)
class OscConfig:
    """robosuite's OSC_POSE defaults as LIBERO configures them (controllers/config/osc_pose.json)."""
    kp: float = 150.0
    damping_ratio: float = 1.0
    null_kp: float = 10.0          # robosuite's nullspace_torques joint_kp
    pos_scale: float = 0.05        # m per unit action
    rot_scale: float = 0.5         # rad per unit action (axis-angle)
    grip_speed: float = 0.01       # PandaGripper.speed, per substep
    substeps: int = SUBSTEPS


@flax.struct.dataclass
class OscState:
    """The controller's state of one world (batched: a leading world axis)."""
    goal_pos: jax.Array            # [3] world frame
    goal_rot: jax.Array            # [3, 3]
    grip: jax.Array                # [2] the fingers' normalised commands in [-1, 1] (robosuite's current_action)
    q_null: jax.Array              # [7] the nullspace target
    torque: jax.Array              # [7] the arm torques of the last substep (after clipping)


def site_pose(data, idx: PandaIndex):
    return data.site_xpos[idx.site], data.site_xmat[idx.site].reshape(3, 3)


def init_state(model: mjx.Model, data, idx: PandaIndex, q_null=None) -> OscState:
    """The state robosuite's reset leaves: the goal at the current grip-site pose, the fingers' command at 0
    (half open), the nullspace target at the current arm configuration (or `q_null`)."""
    d = mjx.kinematics(model, data)
    pos, rot = site_pose(d, idx)
    q0 = data.qpos[idx.arm_qpos] if q_null is None else jnp.asarray(q_null, pos.dtype)
    return OscState(goal_pos=pos, goal_rot=rot, grip=jnp.zeros(2, pos.dtype), q_null=q0,
                    torque=jnp.zeros(7, pos.dtype))


# ---- small linear algebra (unrolled: n <= 7, no LAPACK)
def _cholesky(a):
    n = a.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(s, 1e-12))
        for i in range(j + 1, n):
            L[i][j] = (a[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return L


def spd_solve(a, b):
    """a^-1 b for a symmetric positive definite [n, n] and b [n, m], by an unrolled Cholesky."""
    n = a.shape[-1]
    L = _cholesky(a)
    y = []
    for i in range(n):                                     # L y = b
        y.append((b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):                           # L^T x = y
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def spd_inv(a):
    return spd_solve(a, jnp.eye(a.shape[-1], dtype=a.dtype))


def axis_angle_to_mat(v):
    """Rotation matrix of the axis-angle vector v [3] (identity at 0, differentiable there)."""
    theta2 = jnp.sum(v * v)
    theta = jnp.sqrt(jnp.maximum(theta2, 1e-24))
    small = theta2 < 1e-12
    a = jnp.where(small, 1.0 - theta2 / 6, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24, (1 - jnp.cos(theta)) / jnp.maximum(theta2, 1e-24))
    k = jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], v.dtype)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def orientation_error(goal, current):
    """robosuite's orientation_error: 1/2 sum over columns of current x goal (axis * sin(angle) for small
    errors)."""
    return 0.5 * jnp.sum(jnp.cross(current.T, goal.T), axis=0)


# ---- the controller
def set_goal(state: OscState, pos, rot, action, cfg: OscConfig = OscConfig()) -> OscState:
    """The goal of one control step from the pose at its start and the action (robosuite's set_goal)."""
    a = jnp.clip(action[:6], -1.0, 1.0)
    dpos, drot = a[:3] * cfg.pos_scale, a[3:6] * cfg.rot_scale
    goal_rot = jnp.where(jnp.any(drot != 0), axis_angle_to_mat(drot) @ rot, state.goal_rot)
    return state.replace(goal_pos=pos + dpos, goal_rot=goal_rot)


def torques(model: mjx.Model, data, idx: PandaIndex, state: OscState, cfg: OscConfig = OscConfig()):
    """Arm torques [7] at the data's state (its position and velocity stages computed), clipped to limits."""
    dof = idx.arm_dof
    pos, rot = site_pose(data, idx)
    jacp, jacr = mjx.jac(model, data, pos, idx.site_body)      # [nv, 3] each
    Jp, Jr = jacp[dof].T, jacr[dof].T                         # [3, 7]
    J = jnp.concatenate([Jp, Jr], 0)
    M = mjx.full_m(model, data)[dof][:, dof]
    qd = data.qvel[dof]
    kp = cfg.kp
    kd = 2.0 * np.sqrt(kp) * cfg.damping_ratio
    force = kp * (state.goal_pos - pos) - kd * (Jp @ qd)
    torque = kp * orientation_error(state.goal_rot, rot) - kd * (Jr @ qd)
    Minv_JT = spd_solve(M, J.T)                               # [7, 6]
    lam_pos = spd_inv(Jp @ Minv_JT[:, :3])
    lam_ori = spd_inv(Jr @ Minv_JT[:, 3:])
    lam = spd_inv(J @ Minv_JT)
    tau = Jp.T @ (lam_pos @ force) + Jr.T @ (lam_ori @ torque) + data.qfrc_bias[dof]
    # nullspace: N = I - Jbar J with Jbar = M^-1 J^T lam, so N^T = I - J^T Jbar^T
    kn = cfg.null_kp
    pose = M @ (kn * (state.q_null - data.qpos[idx.arm_qpos]) - 2.0 * np.sqrt(kn) * qd)
    jbar = Minv_JT @ lam                                      # [7, 6]
    tau = tau + pose - J.T @ (jbar.T @ pose)
    limit = jnp.asarray(idx.torque_limit, tau.dtype)
    return jnp.clip(tau, -limit, limit)


def _finger_ctrl(idx: PandaIndex, grip):
    lo, hi = idx.finger_ctrlrange[:, 0], idx.finger_ctrlrange[:, 1]
    return jnp.asarray(0.5 * (lo + hi)) + jnp.asarray(0.5 * (hi - lo)) * grip


def _dynamics(model: mjx.Model, d, idx: PandaIndex, state: OscState, grip_sign, cfg: OscConfig):
    """The rest of a substep once its position and velocity stages ran: torques, fingers, integration."""
    tau = torques(model, d, idx, state, cfg)
    grip = jnp.clip(state.grip + jnp.array([-1.0, 1.0]) * cfg.grip_speed * grip_sign, -1.0, 1.0)
    ctrl = d.ctrl.at[idx.arm_act].set(tau).at[idx.finger_act].set(_finger_ctrl(idx, grip))
    d = d.replace(ctrl=ctrl)
    d = mjx.fwd_actuation(model, d)
    d = mjx.fwd_acceleration(model, d)
    d = mjx.solve(model, d)          # the robot always has constraint rows (joint limits, frictionloss)
    d = mjx.euler(model, d)
    return d, state.replace(grip=grip, torque=tau)


def substep(model: mjx.Model, data, idx: PandaIndex, state: OscState, grip_sign, cfg: OscConfig = OscConfig()):
    """One MuJoCo step with the controller in the loop (the goal as it is): (data, state)."""
    d = mjx.fwd_position(model, data)
    d = mjx.fwd_velocity(model, d)
    return _dynamics(model, d, idx, state, grip_sign, cfg)


def control_step(model: mjx.Model, data, state: OscState, action, *, idx: PandaIndex,
                 cfg: OscConfig = OscConfig()):
    """One 20 Hz control step of one world: (data, state). `cfg.substeps` substeps run under lax.scan; the
    first one's forward pass gives the pose the step's goal is set from. The returned data's kinematics
    (xpos, site_xpos, ...) are recomputed at its final qpos, so observations read the pose reached."""
    action = jnp.asarray(action, data.qpos.dtype)
    grip_sign = jnp.sign(action[6])

    def body(carry, k):
        d, s = carry
        d = mjx.fwd_position(model, d)
        d = mjx.fwd_velocity(model, d)
        pos, rot = site_pose(d, idx)
        s = jax.tree.map(lambda new, old: jnp.where(k == 0, new, old), set_goal(s, pos, rot, action, cfg), s)
        d, s = _dynamics(model, d, idx, s, grip_sign, cfg)
        return (d, s), None
    (data, state), _ = jax.lax.scan(body, (data, state), jnp.arange(cfg.substeps))
    return mjx.kinematics(model, data), state


def jit(fn, **kwargs):
    """jax.jit for functions that run MJX over the robot (shared/compiling.jit: on CPU without XLA's fusion
    emitters). Why it matters most here: MJX's kinematics composes each body's pose from its parent's, level
    by level down the tree, and XLA CPU's fusion emitters (jax 0.10) duplicate that chain of quaternion
    products into every consumer, so its cost grows about tenfold per level past depth 5: mjx.kinematics
    alone takes 85 ms on an 8-deep hinge chain (0.5 ms at depth 5) and ~80 ms on this 12-deep robot; with
    the emitters off it is 0.5 ms at any depth here."""
    return compiling.jit(fn, **kwargs)


def jit_control_step(idx: PandaIndex, cfg: OscConfig = OscConfig(), batched: bool = False):
    """control_step jitted for one robot; batched=True vmaps it over worlds (data, state, action [N, ...];
    the model shared)."""
    fn = functools.partial(control_step, idx=idx, cfg=cfg)
    if batched:
        fn = jax.vmap(fn, in_axes=(None, 0, 0, 0))
    return jit(fn)

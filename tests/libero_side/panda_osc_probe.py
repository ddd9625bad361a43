"""Run in the robosuite venv (tests/test_panda_osc.py). robosuite's own Panda (the robot.xml LIBERO's MountedPanda
loads, on the RethinkMount, with the PandaGripper) on its Lift task, under its own OSC_POSE controller:

1. forward kinematics: for each joint configuration of IN.npz's `configs` [K, 7], the grip site's pose in the
   robot base frame (`fk_pos` [K, 3], `fk_rot` [K, 3, 3]);
2. a rollout: the arm starts at `start` [7] (fingers at the gripper's initial opening, at rest, the
   controller's nullspace target = `start`) and steps IN.npz's `actions` [T, 7]; after every control step
   the grip site's pose in the base frame (`pos` [T + 1, 3], `rot` [T + 1, 3, 3], row 0 = before the first
   step), the arm's joint positions (`qpos` [T + 1, 7]), the fingers' (`fingers` [T + 1, 2]) and the torques
   the controller applied in the step's last substep (`torques` [T, 7]).

    python panda_osc_probe.py IN.npz OUT.npz [--no_fluid]

numpy and robosuite only (no jax in this venv).
"""

import sys

import numpy as np
import robosuite

inp, out = np.load(sys.argv[1]), sys.argv[2]
env = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                     ignore_done=True, initialization_noise=None, control_freq=20, hard_reset=False,
                     controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"))
robot = env.robots[0]
robot.init_qpos = np.asarray(inp["start"], np.float64)
env.reset()          # soft reset (a hard one rebuilds the robots): zero velocities, controller built at init_qpos
m, d = env.sim.model, env.sim.data
if "--no_fluid" in sys.argv:                 # robosuite's air off (density 1.2, viscosity 2e-5)
    m.opt.density, m.opt.viscosity = 0.0, 0.0
site = m.site_name2id(robot.controller.eef_name)
base = m.body_name2id(robot.robot_model.root_body)


def site_in_base():
    base_pos, base_rot = d.body_xpos[base].copy(), d.body_xmat[base].reshape(3, 3).copy()
    pos = base_rot.T @ (d.site_xpos[site] - base_pos)
    rot = base_rot.T @ d.site_xmat[site].reshape(3, 3)
    return pos, rot


# 1. forward kinematics on a copy of the state (restored afterwards)
qpos0, qvel0 = d.qpos.copy(), d.qvel.copy()
fk_pos, fk_rot = [], []
for q in inp["configs"]:
    d.qpos[robot._ref_joint_pos_indexes] = q
    env.sim.forward()
    p, r = site_in_base()
    fk_pos.append(p)
    fk_rot.append(r)
d.qpos[:], d.qvel[:] = qpos0, qvel0
env.sim.forward()

# 2. the rollout
assert np.allclose(robot.controller.initial_joint, inp["start"]), robot.controller.initial_joint
assert np.allclose(d.qpos[robot._ref_joint_pos_indexes], inp["start"])
pos, rot, qpos, fingers, torques = [], [], [], [], []


def record():
    p, r = site_in_base()
    pos.append(p)
    rot.append(r)
    qpos.append(d.qpos[robot._ref_joint_pos_indexes].copy())
    fingers.append(d.qpos[robot._ref_gripper_joint_pos_indexes].copy())


record()
for a in inp["actions"]:
    env.step(np.asarray(a, np.float64))
    record()
    torques.append(robot.torques.copy())
np.savez(out, fk_pos=np.array(fk_pos), fk_rot=np.array(fk_rot), pos=np.array(pos), rot=np.array(rot),
         qpos=np.array(qpos), fingers=np.array(fingers), torques=np.array(torques),
         finger_init=np.asarray(robot.gripper.init_qpos), timestep=m.opt.timestep)

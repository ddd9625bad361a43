"""Run in the robosuite venv (tests/test_libero_bridge.py). Writes an npz of two probes of one Lift env:

1. One observed frame and, for a grid of pixels of each camera (agentview; eye-in-hand as wrist_*), the
   point MuJoCo's own ray caster reports along that pixel's ray, found from MuJoCo's camera definition
   (the fovy frustum through pixel centres, camera looking along its -z with y up), not from our K or
   extrinsics: our frame fields, the pixels, the hit points in the base frame, and the red cube's centre.
2. Random actions of ours, each mapped to LIBERO's by frames.libero_action at the observed state and
   stepped: the state before (`before`), our action (`ours`), and the goal robosuite's OSC_POSE
   controller then set (`goal_pos` [N, 3], `goal_rot` [N, 3, 3], base frame).

    python lift_probe.py OUT.npz [IMAGE_SIZE]
"""

import sys

import mujoco
import numpy as np

from geovla_jax.libero import frames
from geovla_jax.libero.envs import BridgeEnv, EnvSpec

out, size = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 64
env = BridgeEnv(EnvSpec(robosuite_task="Lift", image_size=size))        # agentview and eye-in-hand
frame = env.reset_to(env.sampled_states(1, seed=3)[0])
m, d = env.model, env.data
visible = np.array(env.sim._render_context_offscreen.vopt.geomgroup, np.uint8)   # what the renderer draws
base_pos, base_rot = env.base_pose()
rays = {}
for name, prefix in (("agentview", ""), ("robot0_eye_in_hand", "wrist_")):
    cam = m.camera(name).id
    cam_pos, cam_rot = np.array(d.cam_xpos[cam]), np.array(d.cam_xmat[cam]).reshape(3, 3)
    tan = np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    rows, cols = np.meshgrid(np.arange(0, size, 2), np.arange(0, size, 2), indexing="ij")
    pixels, hits = [], []
    geom_id = np.zeros(1, np.int32)
    for r, c in zip(rows.ravel(), cols.ravel()):
        x = (2 * (c + 0.5) / size - 1) * tan            # square image: aspect 1
        y = (1 - 2 * (r + 0.5) / size) * tan            # row 0 at the top of the upright image
        direction = cam_rot @ np.array([x, y, -1.0])
        direction /= np.linalg.norm(direction)
        dist = mujoco.mj_ray(m, d, cam_pos, direction, visible, 1, -1, geom_id)
        if dist < 0:
            continue
        pixels.append((r, c))
        hits.append(base_rot.T @ (cam_pos + dist * direction - base_pos))
    rays[prefix + "pixels"], rays[prefix + "hits"] = np.array(pixels), np.array(hits)
cube = base_rot.T @ (np.array(d.xpos[m.body("cube_main").id]) - base_pos)

rng = np.random.default_rng(0)
before, ours, goal_pos, goal_rot = [], [], [], []
state = env.observe(render=False)
for _ in range(8):
    action = np.concatenate([rng.uniform(-0.8, 0.8, 3), rng.uniform(-0.3, 0.3, 3), rng.choice([-1.0, 1.0], 1)])
    before.append(state["state"])
    ours.append(action)
    env.step(frames.libero_action(action, state["ee_rot_base"], state["base_rot"]), render=False)
    controller = env.robot.controller
    pos, rot = frames.pose_in_base(base_pos, base_rot, controller.goal_pos, controller.goal_ori)
    goal_pos.append(pos)
    goal_rot.append(rot)
    state = env.observe(render=False)
np.savez(out, cube=cube, before=np.array(before), ours=np.array(ours), goal_pos=np.array(goal_pos),
         goal_rot=np.array(goal_rot), **rays, **{k: v for k, v in frame.items() if k not in ("ee_rot_base", "base_rot")})

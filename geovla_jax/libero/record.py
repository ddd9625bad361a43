"""Scripted demonstrations, written in LIBERO's HDF5 layout (runs in LIBERO's venv). For where LIBERO's
published demonstrations cannot be had: the re-render path starts from files of the same layout.

    python -m geovla_jax.libero.record --robosuite_task=Lift --demos=2 --out=/tmp/demos/lift_demo.hdf5
    python -m geovla_jax.libero.record --suite=libero_goal --task_id=7 --demos=10 \\
        --out=/tmp/demos/libero_goal/turn_on_the_stove_demo.hdf5

Each demonstration starts from a reset with np.random seeded `--seed + k` (LIBERO places the objects from
its BDDL regions, as its own demonstrations began; its 50 evaluation states are not used), then 5 settle
steps (zero motion, gripper open; the re-render drops them as no-ops) and the scripted controller, until
the task succeeds. A demonstration that does not succeed within --max_steps is not written. `states` are
recorded from `BridgeEnv.reset_to(states[0])`, the call the replay makes, so a replay starts from the
same controller and gripper state (neither is part of MuJoCo's flat state).

Scripts (LIBERO actions from the sim's ground truth, world frame; LIBERO's robot base is not rotated):
  Lift                  above the cube, down, close, lift
  libero_goal task 7    "turn on the stove": the closed gripper beside the far end of the knob's bar, then
                        pushed across it, which turns the knob past LIBERO's "on" angle (0.5 rad)
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from geovla_jax.libero import frames
from geovla_jax.libero.demos import DemoWriter
from geovla_jax.libero.envs import BridgeEnv, EnvSpec

SETTLE = np.array([0, 0, 0, 0, 0, 0, -1.0])


def move(env, target, grip: float, hold_rot) -> np.ndarray:
    """LIBERO action toward a world position (proportional, one step reaches 5 cm), holding the grip
    site's world rotation `hold_rot`."""
    d, site = env.data, env.robot.eef_site_id
    rot = np.array(d.site_xmat[site]).reshape(3, 3)
    action = np.zeros(7)
    action[:3] = np.clip((np.asarray(target) - d.site_xpos[site]) / frames.POSITION_SCALE, -1, 1)
    action[3:6] = np.clip(frames.matrix_to_axis_angle(hold_rot @ rot.T) / frames.ROTATION_SCALE, -1, 1)
    action[6] = grip
    return action


class LiftScript:
    """robosuite Lift: open above the cube, descend, close for 10 steps, lift 15 cm."""

    def __init__(self, env):
        self.env, self.phase, self.closed = env, 0, 0
        self.hold = np.array(env.data.site_xmat[env.robot.eef_site_id]).reshape(3, 3)

    def __call__(self) -> np.ndarray:
        d = self.env.data
        cube = np.array(d.xpos[self.env.model.body("cube_main").id])
        ee = np.array(d.site_xpos[self.env.robot.eef_site_id])
        if self.phase == 0:                         # above
            target, grip = cube + [0, 0, 0.08], -1.0
            self.phase += np.linalg.norm(target - ee) < 0.01
        elif self.phase == 1:                       # down to the cube's centre
            target, grip = cube, -1.0
            self.phase += np.linalg.norm(target - ee) < 0.008
        elif self.phase == 2:                       # close
            target, grip = cube, 1.0
            self.closed += 1
            self.phase += self.closed >= 10
        else:                                       # lift
            target, grip = cube + [0, 0, 0.15], 1.0
        return move(self.env, target, grip, self.hold)


class StoveScript:
    """libero_goal task 7, "turn on the stove" (flat_stove_1's knob: a hinge about z, on at >= 0.5 rad)."""

    BAR, SIDE, HEIGHT = 0.042, 0.05, 0.935      # m: knob-bar end from the hinge, approach offset, push height

    def __init__(self, env):
        m, d = env.model, env.data
        self.env, self.phase = env, 0
        self.knob = m.body("flat_stove_1_button").id
        bar = m.geom("flat_stove_1_g19").id        # the knob's bar (a box off the hinge axis)
        rot = np.array(d.xmat[self.knob]).reshape(3, 3)
        local = rot.T @ (d.geom_xpos[bar] - d.xpos[self.knob])
        local[:2] *= self.BAR / np.linalg.norm(local[:2])
        self.tip_local = local                     # the bar's far end; pushing it to -y turns the knob on
        self.hold = np.array(d.site_xmat[env.robot.eef_site_id]).reshape(3, 3)

    def __call__(self) -> np.ndarray:
        d = self.env.data
        tip = d.xpos[self.knob] + np.array(d.xmat[self.knob]).reshape(3, 3) @ self.tip_local
        ee = np.array(d.site_xpos[self.env.robot.eef_site_id])
        if self.phase == 0:
            target = tip + [0, self.SIDE, 0.08]
        elif self.phase == 1:
            target = np.array([tip[0], tip[1] + self.SIDE, self.HEIGHT])
        else:
            target = np.array([tip[0], tip[1] - 0.06, self.HEIGHT])
        if self.phase < 2 and np.linalg.norm(target - ee) < 0.01:
            self.phase += 1
        return move(self.env, target, 1.0, self.hold)


SCRIPTS = {("", "Lift"): LiftScript, ("libero_goal", 7): StoveScript}


def script_for(spec: EnvSpec):
    key = (spec.suite, spec.task_id) if spec.suite else ("", spec.robosuite_task)
    if key not in SCRIPTS:
        raise ValueError(f"no scripted controller for {spec.label}; scripts exist for "
                         f"{[f'{s}/{t}' if s else t for s, t in SCRIPTS]}")
    return SCRIPTS[key]


def record_demo(env: BridgeEnv, start_state, script_cls, *, max_steps: int, settle: int = 5,
                images: bool = True) -> dict | None:
    """One scripted demonstration from `start_state` as DemoWriter.add's fields, or None if it failed."""
    model_xml = env.sim.model.get_xml()
    frame = env.reset_to(start_state, render=images, model_xml=model_xml)
    script = None
    rows = {k: [] for k in ("actions", "states", "robot_states", "agentview_rgb", "eye_in_hand_rgb",
                            "gripper_states", "joint_states", "ee_states")}
    for t in range(settle + max_steps):
        if t == settle:
            script = script_cls(env)
        action = SETTLE if t < settle else script()
        p = env.proprio()
        rows["actions"].append(action)
        rows["states"].append(env.flat_state())
        rows["robot_states"].append(np.concatenate([p["gripper_qpos"], p["eef_pos"], p["eef_quat"]]))
        rows["gripper_states"].append(p["gripper_qpos"])
        rows["joint_states"].append(p["joint_pos"])
        rows["ee_states"].append(np.concatenate([p["eef_pos"], frames.matrix_to_axis_angle(p["eef_rot"])]))
        if images:    # LIBERO stores what robosuite returns: OpenGL row order (upside down)
            rows["agentview_rgb"].append(frames.upright(frame["image"], "opengl"))
            rows["eye_in_hand_rgb"].append(frames.upright(frame["wrist_image"], "opengl"))
        frame, success = env.step(action, render=images)
        if success and t >= settle:
            break
    else:
        return None
    ee = np.stack(rows.pop("ee_states"))
    obs = {"gripper_states": np.stack(rows.pop("gripper_states")), "joint_states": np.stack(rows.pop("joint_states")),
           "ee_states": ee, "ee_pos": ee[:, :3], "ee_ori": ee[:, 3:]}
    for cam in ("agentview_rgb", "eye_in_hand_rgb"):
        pics = rows.pop(cam)
        if pics:
            obs[cam] = np.stack(pics)
    return {"actions": np.stack(rows["actions"]), "states": np.stack(rows["states"]),
            "robot_states": np.stack(rows["robot_states"]), "obs": obs, "model_file": model_xml}


def writer_for(env: BridgeEnv, path: str) -> DemoWriter:
    if env.spec.suite:
        task = env._bench.get_task(env.spec.task_id)
        from libero.libero import get_libero_path

        bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
        return DemoWriter(path, env_name=env._env.problem_name, instruction=env.instruction,
                          problem_name=env._env.problem_name, domain_name=env._env.domain_name,
                          bddl_file_name=bddl, env_kwargs={"camera_heights": env.spec.image_size})
    return DemoWriter(path, env_name=env.spec.robosuite_task, instruction=env.instruction,
                      env_kwargs={"robots": "Panda", "controller": "OSC_POSE", "control_freq": 20})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="", help="LIBERO suite (with --task_id)")
    p.add_argument("--task_id", type=int, default=0)
    p.add_argument("--robosuite_task", default="", help="a robosuite task instead (Lift)")
    p.add_argument("--demos", type=int, default=10, help="demonstrations to write")
    p.add_argument("--out", required=True, help="HDF5 file to write")
    p.add_argument("--seed", type=int, default=1000, help="seed of the first reset (demo k: seed + attempt k)")
    p.add_argument("--max_steps", type=int, default=300)
    p.add_argument("--image_size", type=int, default=128, help="agentview / eye-in-hand RGB stored (0 = none)")
    p.add_argument("--max_attempts", type=int, default=0, help="resets tried (default 2 x --demos)")
    args = p.parse_args(argv)
    spec = EnvSpec(suite=args.suite, task_id=args.task_id, robosuite_task=args.robosuite_task,
                   image_size=max(args.image_size, 8))
    script_cls = script_for(spec)
    env = BridgeEnv(spec)
    attempts = args.max_attempts or 2 * args.demos
    t0, failed = time.time(), 0
    with writer_for(env, args.out) as writer:
        for k in range(attempts):
            if writer.count == args.demos:
                break
            start = env.sampled_states(1, seed=args.seed + k)[0]
            demo = record_demo(env, start, script_cls, max_steps=args.max_steps, images=args.image_size > 0)
            if demo is None:
                failed += 1
            else:
                writer.add(**demo)
            print(f"{spec.label}: attempt {k}: {'ok, ' + str(len(demo['actions'])) + ' steps' if demo else 'failed'} "
                  f"({writer.count}/{args.demos} written, {time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(f"wrote {writer.count} demonstrations to {args.out} ({failed} scripted attempts failed)")
    return 0 if writer.count == args.demos else 1


if __name__ == "__main__":
    sys.exit(main())

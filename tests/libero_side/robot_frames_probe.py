"""Run in LIBERO's venv (numpy, robosuite 1.4, LIBERO; no jax). Measures, from LIBERO's own MuJoCo model and
data, where the robot and the cameras stand in each of LIBERO's five problem types, in world coordinates and
in LIBERO's *workspace frame* (the frame the BDDL regions are given in: world minus the problem's
`workspace_offset`, a pure translation, so quaternions / rotations are the same in both):

  - workspace_offset (the problem env's attribute) and the arena type
  - robot0's root body (robot_model.root_body, 'robot0_base') and 'robot0_link0': world pos, quat (wxyz)
  - the mount: the bodies named 'mount0_*', how many geoms they hold (0: no mount, as OnTheGroundPanda)
  - the table top: the highest top face (world z) of the table fixture's collision boxes that cover the
    workspace's xy ('table' / 'main_table' / 'kitchen_table' / 'living_room_table' / 'study_table' and their
    child bodies; the floor plane for the floor problem), cross-checked by a downward ray at the
    workspace's xy that stops at the first collision geom of that fixture
  - 'agentview': world pos, quat (wxyz), fovy; 'robot0_eye_in_hand': pos / quat relative to its parent body,
    the parent's name, fovy, and its world pose
  - the grip site 'gripper0_grip_site' (robot.eef_site_id, the point OSC_POSE acts on): world pos and 3x3
    rotation after a plain env.reset() (arm at the robot's init_qpos) and after init state 0 of the task's
    LIBERO init file (BridgeEnv.reset_to, as evaluation starts)

one task per problem type (TASKS below; indices from geovla_jax/sim/data/libero_tasks.json). With --render it
also renders LIBERO's agentview of one task's init state 0 (BridgeEnv, upright, row 0 = top) to a PNG, and
saves that frame's image, depth (metres), intrinsics and extrinsics (camera -> base, OpenCV axes) to an npz.

    source /tmp/libero_wt/env.sh
    PYTHONPATH=/work/main:$PYTHONPATH $LIBERO_PY tests/libero_side/robot_frames_probe.py \
        geovla_jax/sim/data/libero_robot_frames.json
    PYTHONPATH=/work/main:$PYTHONPATH $LIBERO_PY tests/libero_side/robot_frames_probe.py --render-only \
        --render docs/figures/libero_agentview_libero_goal_0.png /tmp/libero_frames/libero_goal_0.npz
"""

from __future__ import annotations

import argparse
import datetime
import json
import os

import mujoco
import numpy as np

from geovla_jax.libero.envs import BridgeEnv, EnvSpec, libero_task

TASKS = {   # problem -> (suite, task index); scene in the comment (libero_tasks.json)
    "LIBERO_Tabletop_Manipulation": ("libero_spatial", 0),               # libero_spatial
    "LIBERO_Kitchen_Tabletop_Manipulation": ("libero_90", 0),            # KITCHEN_SCENE10
    "LIBERO_Living_Room_Tabletop_Manipulation": ("libero_90", 46),       # LIVING_ROOM_SCENE1
    "LIBERO_Study_Tabletop_Manipulation": ("libero_90", 73),             # STUDY_SCENE1
    "LIBERO_Floor_Manipulation": ("libero_object", 0),                   # libero_object
}
TABLE_BODIES = ("table", "main_table", "kitchen_table", "living_room_table", "study_table", "floor")


def r(x, n=6):
    return np.round(np.asarray(x, np.float64), n).tolist()


def mat2quat(mat) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, np.float64).reshape(9))
    return q


def subtree(m, root: int) -> set:
    out = {root}
    for b in range(root + 1, m.nbody):
        if m.body_parentid[b] in out:
            out.add(b)
    return out


def is_collision(m, g) -> bool:
    return bool(m.geom_contype[g] or m.geom_conaffinity[g])


def table_top(m, d, offset) -> dict:
    """The table fixture's top surface z (world) at the workspace's xy, from its collision boxes and a ray."""
    names = [m.body(b).name for b in range(m.nbody)]
    root_name = next((n for n in TABLE_BODIES if n in names), None)
    if root_name is None:
        return {"body": None, "candidates": [n for n in names if "table" in n or "floor" in n]}
    bodies = subtree(m, names.index(root_name))
    wx, wy = offset[0], offset[1]
    boxes = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in bodies or not is_collision(m, g):
            continue
        pos, rot = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            boxes.append({"geom": g, "type": "plane", "top_z": float(pos[2]), "covers_workspace_xy": True})
            continue
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        half = np.abs(rot) @ m.geom_size[g]          # world-axis half extents of the (rotated) box
        covers = bool(abs(wx - pos[0]) <= half[0] and abs(wy - pos[1]) <= half[1])
        boxes.append({"geom": g, "type": "box", "top_z": float(pos[2] + half[2]), "center": r(pos),
                      "half_extents_world": r(half), "covers_workspace_xy": covers})
    covering = [b for b in boxes if b["covers_workspace_xy"]]
    best = max(covering or boxes, key=lambda b: b["top_z"]) if boxes else None
    # downward ray at the workspace's xy: the first collision geom of the fixture it meets
    start, down, hit_z = np.array([wx, wy, 3.0]), np.array([0.0, 0.0, -1.0]), None
    geom_id = np.zeros(1, np.int32)
    for _ in range(50):
        dist = mujoco.mj_ray(m, d, start, down, None, 1, -1, geom_id)
        if dist < 0:
            break
        g = int(geom_id[0])
        if m.geom_bodyid[g] in bodies and is_collision(m, g):
            hit_z = float(start[2] - dist)
            break
        start = start + (dist + 1e-6) * down
    return {"body": root_name, "top_z_world": best["top_z"] if best else None, "top_geom": best,
            "ray_top_z_world": hit_z, "n_collision_geoms": len(boxes)}


def grip_site(env) -> dict:
    d, s = env.data, env.robot.eef_site_id
    return {"site": env.model.site(s).name, "pos_world": r(d.site_xpos[s]),
            "rot_world": r(d.site_xmat[s].reshape(3, 3))}


def probe(problem: str, suite: str, task_id: int) -> dict:
    env = BridgeEnv(EnvSpec(suite=suite, task_id=task_id, image_size=64))
    se = env._suite_env
    if type(se).__name__.lower() != problem.lower():
        raise RuntimeError(f"{suite}/{task_id} builds {type(se).__name__}, expected {problem}")
    env._env.reset()
    env.sim.forward()
    after_reset = grip_site(env)
    joints_reset = [float(env.data.qpos[i]) for i in env.robot._ref_joint_pos_indexes]
    env.reset_to(env.init_states()[0], render=False)
    m, d = env.model, env.data
    offset = np.asarray(se.workspace_offset, np.float64)
    ws = lambda p: r(np.asarray(p) - offset)

    def body(name):
        b = m.body(name).id
        return {"name": name, "parent": m.body(m.body_parentid[b]).name, "pos_world": r(d.xpos[b]),
                "pos_workspace": ws(d.xpos[b]), "quat_wxyz": r(d.xquat[b])}

    names = [m.body(b).name for b in range(m.nbody)]
    mount = [n for n in names if n.startswith("mount0")]
    mount_geoms = sum(int(m.body_geomnum[m.body(n).id]) for n in mount)
    table = table_top(m, d, offset)
    link0 = body("robot0_link0")

    av = m.camera("agentview").id
    eih = m.camera("robot0_eye_in_hand").id
    row = {
        "task": {"suite": suite, "index": task_id, "language": libero_task(suite, task_id)[1].language},
        "problem_class": type(se).__name__, "arena_type": getattr(se, "_arena_type", None),
        "robot_model": type(env.robot.robot_model).__name__,
        "workspace_offset": r(offset),
        "root_body": body(env.robot.robot_model.root_body), "link0": link0,
        "mount": {"bodies": mount, "n_geoms": mount_geoms,
                  "mount_type": type(env.robot.robot_model.mount).__name__ if getattr(env.robot.robot_model, "mount", None) else None,
                  "base_pos_world": r(d.xpos[m.body("mount0_base").id]) if "mount0_base" in names else None},
        "table_top": dict(table, top_z_workspace=None if table.get("top_z_world") is None
                          else round(table["top_z_world"] - offset[2], 6)),
        "link0_above_table_top": None if table.get("top_z_world") is None
        else round(link0["pos_world"][2] - table["top_z_world"], 6),
        "agentview": {"pos_world": r(d.cam_xpos[av]), "pos_workspace": ws(d.cam_xpos[av]),
                      "quat_wxyz": r(mat2quat(d.cam_xmat[av])), "fovy_deg": float(m.cam_fovy[av]),
                      "parent": m.body(m.cam_bodyid[av]).name},
        "eye_in_hand": {"parent": m.body(m.cam_bodyid[eih]).name, "pos_in_parent": r(m.cam_pos[eih]),
                        "quat_in_parent_wxyz": r(m.cam_quat[eih]), "fovy_deg": float(m.cam_fovy[eih]),
                        "pos_world_init_state0": r(d.cam_xpos[eih]),
                        "pos_workspace_init_state0": ws(d.cam_xpos[eih]),
                        "quat_world_init_state0_wxyz": r(mat2quat(d.cam_xmat[eih]))},
        "grip_site_after_reset": dict(after_reset, pos_workspace=ws(after_reset["pos_world"]),
                                      joint_pos=r(joints_reset)),
        "grip_site_init_state0": dict(grip_site(env), pos_workspace=ws(d.site_xpos[env.robot.eef_site_id]),
                                      joint_pos=r([d.qpos[i] for i in env.robot._ref_joint_pos_indexes])),
    }
    env.close()
    return row


def render(png: str, npz: str, suite: str, task_id: int, size: int = 256):
    from PIL import Image

    env = BridgeEnv(EnvSpec(suite=suite, task_id=task_id, image_size=size, cameras=("agentview",)))
    frame = env.reset_to(env.init_states()[0])
    os.makedirs(os.path.dirname(png) or ".", exist_ok=True)
    os.makedirs(os.path.dirname(npz) or ".", exist_ok=True)
    Image.fromarray(frame["image"]).save(png)
    base_pos, base_rot = env.base_pose()
    np.savez(npz, image=frame["image"], depth=frame["depth"], camera_intrinsics=frame["camera_intrinsics"],
             camera_extrinsics=frame["camera_extrinsics"], base_pos=base_pos, base_rot=base_rot,
             workspace_offset=np.asarray(env._suite_env.workspace_offset, np.float64),
             state=frame["state"], flat_state=env.flat_state(), suite=suite, task_id=task_id,
             instruction=env.instruction)
    print(f"wrote {png} and {npz}: image {frame['image'].shape}, depth {frame['depth'].min():.3f}.."
          f"{frame['depth'].max():.3f} m")
    env.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="?", help="JSON to write (one row per problem type)")
    ap.add_argument("--render", nargs=2, metavar=("PNG", "NPZ"))
    ap.add_argument("--render-task", nargs=2, default=("libero_goal", "0"), metavar=("SUITE", "TASK"))
    ap.add_argument("--render-only", action="store_true")
    args = ap.parse_args()
    if not args.render_only:
        rows, errors = {}, {}
        for problem, (suite, task_id) in TASKS.items():
            try:
                rows[problem] = probe(problem, suite, task_id)
            except Exception as exc:        # one env failing must not lose the others
                errors[problem] = f"{suite}/{task_id}: {type(exc).__name__}: {exc}"
        out = {"date": datetime.date.today().isoformat(), "measured_by": "tests/libero_side/robot_frames_probe.py",
               "frame_note": "pos_workspace = pos_world - workspace_offset; quaternions wxyz; rotations R_world<-site",
               "problems": rows, "errors": errors}
        text = json.dumps(out, indent=1)
        if args.out:
            with open(args.out, "w") as f:
                f.write(text + "\n")
        print(text)
    if args.render:
        render(args.render[0], args.render[1], args.render_task[0], int(args.render_task[1]))


if __name__ == "__main__":
    main()

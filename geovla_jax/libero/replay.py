"""The re-render worker (runs in LIBERO's venv): one LIBERO-layout demonstration replayed in its env from its
initial state, re-rendered with metric depth and the camera matrices, as one episode of our RLDS layout.

Like OpenVLA's regeneration of LIBERO's demonstrations it keeps only demonstrations whose replay succeeds
and drops no-op actions (position and rotation below 1e-4 while the gripper command repeats the last kept
one's). Unlike it, every recorded action is still executed (no-ops are only left out of the episode) and
there are no extra settle steps, so the replay follows the recorded states: the largest deviation from
them is reported per demonstration (`max_state_error`; 0 for our own recordings, a little above for
demonstrations recorded elsewhere, as LIBERO's own replay warns).

    python -m geovla_jax.libero.replay --list FILE.hdf5 ...     # JSON: what each file is, its env, demos
    python -m geovla_jax.libero.replay --serve                  # jobs on stdin, results on stdout (rerender.py)

Jobs and results are JSON lines; library output goes to stderr, so stdout carries only results.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys

import numpy as np

from geovla_jax.libero import frames
from geovla_jax.libero.demos import file_info, load_demo
from geovla_jax.libero.envs import BridgeEnv, EnvSpec, instruction_of, libero_task
from geovla_jax.shared.files import atomic_write

NOOP_THRESHOLD = 1e-4
FRAME_FIELDS = ("image", "depth", "camera_intrinsics", "camera_extrinsics", "wrist_image", "wrist_depth",
                "wrist_camera_intrinsics", "wrist_camera_extrinsics", "state")


def noop_mask(actions, threshold: float = NOOP_THRESHOLD) -> np.ndarray:
    """bool [T]: action t is a no-op (no motion, and the gripper command of the last kept action)."""
    noop, last_grip = np.zeros(len(actions), bool), None
    for t, a in enumerate(np.asarray(actions, np.float64)):
        if np.linalg.norm(a[:6]) < threshold and (last_grip is None or a[6] == last_grip):
            noop[t] = True
        else:
            last_grip = a[6]
    return noop


def spec_of_file(info: dict, image_size: int, suite: str = "") -> EnvSpec:
    """The env a demonstration file was recorded in: LIBERO's task whose BDDL file it names (suite from the
    BDDL's folder unless given), else the robosuite task of its env_name."""
    if info["bddl_file"]:
        suite = suite or info["suite"]
        bench, _ = libero_task(suite, 0)
        names = [bench.get_task(i).bddl_file for i in range(bench.n_tasks)]
        if info["bddl_file"] not in names:
            raise ValueError(f"{info['path']}: its BDDL file {info['bddl_file']!r} is no task of {suite}")
        return EnvSpec(suite=suite, task_id=names.index(info["bddl_file"]), image_size=image_size)
    return EnvSpec(robosuite_task=info["env_name"], image_size=image_size)


def replay(env: BridgeEnv, demo: dict, *, threshold: float = NOOP_THRESHOLD) -> dict:
    """Replay `demo` ({actions [T, 7], states [T, S], model_file}); returns {'columns': kept steps' fields [T', ...]
    (our action, frames, state), 'summary': counts, success, state error, kept and why}."""
    actions, states = demo["actions"], demo["states"]
    noop = noop_mask(actions, threshold)
    cols = {k: [] for k in FRAME_FIELDS + ("action",)}
    frame = env.reset_to(states[0], render=not noop[0], model_xml=demo.get("model_file", ""))
    error, success = 0.0, False
    for t, action in enumerate(actions):
        if not noop[t]:
            for k in FRAME_FIELDS:
                cols[k].append(frame[k])
            cols["action"].append(frames.our_action(action, frame["ee_rot_base"], frame["base_rot"]))
        render_next = t + 1 < len(actions) and not noop[t + 1]
        frame, success = env.step(action, render=render_next)
        if t + 1 < len(actions):
            error = max(error, float(np.abs(env.flat_state()[1:] - states[t + 1][1:]).max()))
    kept = bool(success and (~noop).any())
    reason = ("kept" if kept else "every action is a no-op" if noop.all() else
              "replay ended without the task's success")
    summary = {"steps": int(len(actions)), "noops": int(noop.sum()), "success": bool(success), "kept": kept,
               "reason": reason, "max_state_error": error, "instruction": env.instruction,
               "image_size": env.spec.image_size}
    return {"columns": {k: np.stack(v) for k, v in cols.items() if v}, "summary": summary}


def save_episode(path: str, result: dict) -> None:
    """npz (atomic, no pickle): the kept steps' columns and the summary as JSON; a dropped demonstration
    keeps only its summary, which is what tells a resumed run it is done."""
    arrays = dict(result["columns"]) if result["summary"]["kept"] else {}
    arrays["summary"] = np.array(json.dumps(result["summary"]))

    def write(tmp):
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        with open(tmp, "wb") as f:
            f.write(buf.getvalue())

    atomic_write(path, write)


def load_episode(path: str) -> tuple[dict, dict]:
    """(columns, summary) of a file save_episode wrote."""
    with np.load(path, allow_pickle=False) as z:
        columns = {k: z[k] for k in z.files if k != "summary"}
        summary = json.loads(str(z["summary"]))
    return columns, summary


def serve(jobs, results) -> None:
    """Run jobs {file, demo, out, spec: EnvSpec fields} from the `jobs` lines; one result line each."""
    env = None
    for line in jobs:
        if not line.strip():
            continue
        job = json.loads(line)
        try:
            spec = EnvSpec(**{**job["spec"], "cameras": tuple(job["spec"]["cameras"])})
            if env is None or env.spec != spec:
                if env is not None:
                    env.close()
                env = BridgeEnv(spec)
            result = replay(env, load_demo(job["file"], job["demo"]))
            save_episode(job["out"], result)
            out = {"out": job["out"], **result["summary"]}
        except Exception as e:  # noqa: BLE001 - reported to the driver, which names the demo and stops
            out = {"out": job["out"], "error": f"{type(e).__name__}: {e}"}
        results.write(json.dumps(out) + "\n")
        results.flush()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--list", nargs="*", default=None, help="HDF5 files: print what each holds (JSON)")
    p.add_argument("--serve", action="store_true", help="replay jobs from stdin (JSON lines)")
    p.add_argument("--suite", default="", help="--list: the LIBERO suite (default: each BDDL file's folder)")
    p.add_argument("--image_size", type=int, default=128)
    args = p.parse_args(argv)
    results = os.fdopen(os.dup(1), "w")     # the protocol; everything printed by libraries goes to stderr
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    if args.list is not None:
        infos = []
        for path in args.list:
            info = file_info(path)
            spec = spec_of_file(info, args.image_size, args.suite)
            infos.append({**info, "spec": {**vars(spec), "cameras": list(spec.cameras)},
                          "instruction": info["instruction"] or instruction_of(spec)})
        results.write(json.dumps(infos) + "\n")
    elif args.serve:
        serve(sys.stdin, results)
    else:
        p.error("give --list FILES or --serve")
    results.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Re-render LIBERO-layout HDF5 demonstrations with depth into our RLDS layout (runs in our venv; the
replays run in LIBERO's, as `python -m geovla_jax.libero.replay --serve` workers).

    python -m geovla_jax.libero.rerender --demos=DIR_OR_FILES --data_dir=/data/tfds --name=libero_goal_depth \\
        --libero_python=$LIBERO_PY [--libero_pythonpath=$LIBERO_PYTHONPATH] [--image_size=128] [--workers=2]

then `train.py --config.data.data_dir=/data/tfds --config.data.datasets="(('libero_goal_depth', 1.0),)"`.

Each demonstration is replayed from its initial state in its own env (its file's BDDL task, or robosuite
task), re-rendered at --image_size: agentview RGB + metric depth + K + camera -> base as the main camera,
the eye-in-hand camera as `wrist_*` fields, the state vector and our actions (libero/frames.py). Demos
whose replay does not succeed are dropped, and so are no-op actions (replay.py). One npz per demo lands
in --staging as it finishes, so a killed run resumes where it stopped; when all are done the kept ones
are written as the TFDS dataset `--name` (again from the staging files, so it can be rewritten at any
time) and `<staging>/summary.json` says how many were kept and dropped, and why.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import subprocess
import sys
import threading

from geovla_jax.libero.replay import load_episode
from geovla_jax.shared.files import write_json

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
WRIST_EXTRAS = ("wrist_depth", "wrist_camera_intrinsics", "wrist_camera_extrinsics")


def demo_files(paths) -> list[str]:
    """HDF5 files from files and directories (a directory: its *.hdf5, sorted)."""
    files = []
    for path in paths:
        if os.path.isdir(path):
            files += sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".hdf5"))
        elif os.path.isfile(path):
            files.append(path)
        else:
            raise FileNotFoundError(f"--demos: {path!r} is neither an HDF5 file nor a directory")
    if not files:
        raise FileNotFoundError(f"--demos: no .hdf5 files in {list(paths)}")
    return files


def worker_env(libero_pythonpath: str) -> dict:
    """The environment of a process in LIBERO's venv: this repository and LIBERO on PYTHONPATH, and a
    headless OpenGL (EGL unless MUJOCO_GL says otherwise)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (REPO, libero_pythonpath) if p)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    return env


def list_demos(python: str, env: dict, files, image_size: int, suite: str) -> list[dict]:
    """What each file holds (replay.py --list, run in LIBERO's venv)."""
    cmd = [python, "-m", "geovla_jax.libero.replay", "--list", *files, f"--image_size={image_size}"]
    if suite:
        cmd.append(f"--suite={suite}")
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"listing the demonstrations failed ({' '.join(cmd[:4])} ...):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def staged_path(staging: str, info: dict, demo: str) -> str:
    return os.path.join(staging, os.path.splitext(os.path.basename(info["path"]))[0], f"{demo}.npz")


def run_workers(python: str, env: dict, jobs: list[dict], workers: int, log_dir: str, progress=None) -> list[dict]:
    """Run replay jobs on `workers` LIBERO processes, each taking the next job when it finishes one;
    returns the result lines. A failed job stops the run, naming its demonstration and the worker's log."""
    todo, done = queue.Queue(), queue.Queue()
    for job in jobs:
        todo.put(job)

    def work(i):
        log = os.path.join(log_dir, f"worker{i}.log")
        with open(log, "a") as err:
            proc = subprocess.Popen([python, "-m", "geovla_jax.libero.replay", "--serve"], env=env, text=True,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
            try:
                while True:
                    try:
                        job = todo.get_nowait()
                    except queue.Empty:
                        break
                    proc.stdin.write(json.dumps(job) + "\n")
                    proc.stdin.flush()
                    line = proc.stdout.readline()
                    done.put(json.loads(line) if line else
                             {"out": job["out"], "error": f"worker {i} exited (rc {proc.poll()}); see {log}"})
            finally:
                proc.stdin.close()
                proc.wait()

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(min(workers, len(jobs)))]
    for t in threads:
        t.start()
    results = []
    while len(results) < len(jobs):
        result = done.get()
        if "error" in result:
            while not todo.empty():           # stop handing out jobs; running ones finish
                todo.get_nowait()
            raise RuntimeError(f"replaying {result['out']} failed: {result['error']}")
        results.append(result)
        if progress is not None:
            progress(result)
    for t in threads:
        t.join()
    return results


def episodes(staged):
    """(npz path, spec, demo index) of kept demonstrations -> episode dicts of the RLDS writer."""
    for path, spec, demo_index in staged:
        columns, summary = load_episode(path)
        if not summary["kept"]:
            continue
        obs = {k: columns[k] for k in ("image", "depth", "camera_intrinsics", "camera_extrinsics", "state",
                                       "wrist_image", *WRIST_EXTRAS) if k in columns}
        yield {"steps": {"observation": obs, "action": columns["action"],
                         "language_instruction": summary["instruction"]},
               "episode_metadata": {"task_id": spec["task_id"], "init_id": demo_index, "success": True,
                                    "suite": spec["suite"] or f"robosuite_{spec['robosuite_task']}"}}


def summarize(infos, staging) -> dict:
    """Kept / dropped counts per file and over all, with the reasons, from the staged summaries."""
    files, reasons = [], {}
    for info in infos:
        rows = [load_episode(staged_path(staging, info, d))[1] for d in info["demos"]]
        kept = [r for r in rows if r["kept"]]
        for r in rows:
            if not r["kept"]:
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        files.append({"file": os.path.basename(info["path"]), "instruction": info["instruction"],
                      "demos": len(rows), "kept": len(kept), "dropped": len(rows) - len(kept),
                      "noops_dropped": int(sum(r["noops"] for r in kept)),
                      "steps_kept": int(sum(r["steps"] - r["noops"] for r in kept)),
                      "max_state_error": max(r["max_state_error"] for r in rows)})
    total = {k: sum(f[k] for f in files) for k in ("demos", "kept", "dropped", "noops_dropped", "steps_kept")}
    return {"files": files, "total": total, "dropped_because": reasons}


def summary_table(summary: dict) -> str:
    lines = ["| file | instruction | demos | kept | dropped | no-ops dropped | steps kept | max state error |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for f in summary["files"]:
        lines.append(f"| {f['file']} | {f['instruction']} | {f['demos']} | {f['kept']} | {f['dropped']} | "
                     f"{f['noops_dropped']} | {f['steps_kept']} | {f['max_state_error']:.2g} |")
    t = summary["total"]
    lines.append(f"| **all** | | {t['demos']} | {t['kept']} | {t['dropped']} | {t['noops_dropped']} | "
                 f"{t['steps_kept']} | |")
    why = ", ".join(f"{n} x {r}" for r, n in summary["dropped_because"].items()) or "none"
    return "\n".join(lines) + f"\n\ndropped: {why}\n"


def rerender(demos, *, data_dir: str, name: str, libero_python: str, libero_pythonpath: str = "",
             image_size: int = 128, workers: int = 2, suite: str = "", staging: str = "",
             image_encoding: str = "png", progress: bool = True) -> dict:
    """The command's work; returns the summary (plus 'path', the dataset written, or None if none kept)."""
    from tqdm import tqdm

    from geovla_jax.data import rlds_writer

    staging = staging or os.path.join(data_dir, f"{name}.staging")
    os.makedirs(staging, exist_ok=True)
    env = worker_env(libero_pythonpath)
    infos = list_demos(libero_python, env, demo_files(demos), image_size, suite)
    jobs = []
    for info in infos:
        for demo in info["demos"]:
            out = staged_path(staging, info, demo)
            if not os.path.exists(out):
                os.makedirs(os.path.dirname(out), exist_ok=True)
                jobs.append({"file": info["path"], "demo": demo, "out": out, "spec": info["spec"]})
            elif load_episode(out)[1]["image_size"] != image_size:     # resume: a staged demo is done
                raise ValueError(f"{out} was rendered at {load_episode(out)[1]['image_size']} px, not "
                                 f"--image_size={image_size}: give another --staging, or the same size")
    total = sum(len(i["demos"]) for i in infos)
    bar = tqdm(total=total, initial=total - len(jobs), desc=f"re-render {name}", unit="demo",
               disable=not progress, dynamic_ncols=True)
    counts = {"kept": 0, "dropped": 0}

    def tick(result):
        counts["kept" if result["kept"] else "dropped"] += 1
        bar.update(1)
        bar.set_postfix(counts)

    run_workers(libero_python, env, jobs, workers, staging, tick)
    bar.close()
    summary = summarize(infos, staging)
    staged = [(staged_path(staging, i, d), i["spec"], int(d.split("_")[1])) for i in infos for d in i["demos"]]
    path = None
    if summary["total"]["kept"]:
        target = os.path.join(data_dir, name)
        if os.path.isdir(target):                   # rewritten from the staging files, which hold everything
            shutil.rmtree(target)
        s = image_size
        path = rlds_writer.write_rlds_dataset(
            episodes(staged), data_dir=data_dir, name=name, image_shape=(s, s, 3), depth_shape=(s, s),
            image_encoding=image_encoding, image_extras={"wrist_image": (s, s, 3)},
            observation_extras={"wrist_depth": (s, s), "wrist_camera_intrinsics": (3, 3),
                                "wrist_camera_extrinsics": (4, 4)},
            description=f"LIBERO demonstrations re-rendered with depth at {s} px (geovla_jax/libero/rerender.py)")
    summary.update(path=path, image_size=image_size)
    write_json(os.path.join(staging, "summary.json"), summary)
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True, help="LIBERO-layout HDF5 files or directories of them, comma-separated")
    p.add_argument("--data_dir", required=True, help="TFDS data dir to write the dataset into")
    p.add_argument("--name", required=True, help="dataset name (e.g. libero_goal_depth)")
    p.add_argument("--libero_python", default=os.environ.get("LIBERO_PY", ""),
                   help="python of LIBERO's venv (default $LIBERO_PY)")
    p.add_argument("--libero_pythonpath", default=os.environ.get("LIBERO_PYTHONPATH", ""),
                   help="PYTHONPATH LIBERO needs in its venv: its checkout (default $LIBERO_PYTHONPATH)")
    p.add_argument("--image_size", type=int, default=128, help="rendered RGB and depth size (square), both cameras")
    p.add_argument("--workers", type=int, default=2, help="LIBERO env processes replaying in parallel")
    p.add_argument("--suite", default="", help="LIBERO suite of the files (default: each BDDL file's folder)")
    p.add_argument("--staging", default="", help="per-demo npz files (default <data_dir>/<name>.staging)")
    p.add_argument("--image_encoding", default="png", choices=["png", "jpeg"], help="RLDS image encoding")
    args = p.parse_args(argv)
    if not args.libero_python:
        p.error("--libero_python (or $LIBERO_PY) is required: the python of LIBERO's venv")
    summary = rerender([d for d in args.demos.split(",") if d], data_dir=args.data_dir, name=args.name,
                       libero_python=args.libero_python, libero_pythonpath=args.libero_pythonpath,
                       image_size=args.image_size, workers=args.workers, suite=args.suite, staging=args.staging,
                       image_encoding=args.image_encoding)
    print(summary_table(summary))
    print(f"wrote {summary['path']}" if summary["path"] else "no demonstration kept: no dataset written")
    return 0


if __name__ == "__main__":
    sys.exit(main())

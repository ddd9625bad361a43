"""LIBERO env speed on this CPU, in 1 and 2 processes: LIBERO as its users run it, and the bridge's
evaluation and re-render steps (runs in LIBERO's venv: numpy, robosuite, LIBERO).

    $LIBERO_PY bench/libero_envs.py --suite=libero_goal --task_id=7 --steps=60 --processes=1,2 [--out=FILE.json]

Modes, each stepping small random actions from LIBERO's initial state 0 after a reset (timed apart):
  libero     LIBERO's OffScreenRenderEnv with its own camera observables: agentview + eye-in-hand RGB-D at
             --image_size (what LIBERO's own evaluation and create_dataset.py pay per step)
  eval       geovla_jax.libero.envs.BridgeEnv, agentview RGB-D (what the evaluation client renders)
  rerender   BridgeEnv, both cameras RGB-D (what a re-rendered demonstration step costs)
  physics    BridgeEnv without rendering
Episodes per hour (per mode, all processes): 3600 * P / (reset + (5 settle + budget) / steps/s), the
suite's step budget (libero_goal: 300) for an episode that runs to its end.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import queue
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

MODES = ("libero", "eval", "rerender", "physics")
BUDGETS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}


def run_mode(mode: str, suite: str, task_id: int, size: int, steps: int, barrier, out):
    from geovla_jax.libero.envs import BridgeEnv, EnvSpec, libero_task

    rng = np.random.default_rng(os.getpid())
    actions = np.concatenate([rng.uniform(-0.3, 0.3, (steps, 6)), -np.ones((steps, 1))], 1)
    if mode == "libero":
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        bench, task = libero_task(suite, task_id)
        env = OffScreenRenderEnv(bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder,
                                                             task.bddl_file),
                                 camera_heights=size, camera_widths=size, camera_depths=True)
        init = bench.get_task_init_states(task_id)[0]
        t0 = time.perf_counter()
        env.reset()
        env.set_init_state(init)
        reset_s = time.perf_counter() - t0
        step = env.step
    else:
        cams = ("agentview",) if mode == "eval" else ("agentview", "robot0_eye_in_hand")
        env = BridgeEnv(EnvSpec(suite=suite, task_id=task_id, image_size=size, cameras=cams))
        init = env.init_states(1)[0]
        t0 = time.perf_counter()
        env.reset_to(init, render=False)
        reset_s = time.perf_counter() - t0
        render = mode != "physics"
        step = lambda a: env.step(a, render=render)   # noqa: E731
    for a in actions[:3]:                              # first renders set up GL state
        step(a)
    barrier.wait()                                     # all processes step together
    t0 = time.perf_counter()
    for a in actions:
        step(a)
    out.put({"steps_per_s": steps / (time.perf_counter() - t0), "reset_s": reset_s})


def measure(mode, processes, args):
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=run_mode, args=(mode, args.suite, args.task_id, args.image_size, args.steps,
                                                barrier, out)) for _ in range(processes)]
    for p in procs:
        p.start()
    rows = []
    while len(rows) < processes:          # a process that dies says so, instead of leaving us waiting
        try:
            rows.append(out.get(timeout=5))
        except queue.Empty:
            dead = [q.exitcode for q in procs if q.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"{mode}: a benchmark process exited with {dead} (its traceback is above)")
    for p in procs:
        p.join()
    sps = [r["steps_per_s"] for r in rows]
    reset = float(np.mean([r["reset_s"] for r in rows]))
    budget = BUDGETS.get(args.suite, 300)
    eph = processes * 3600 / (reset + (5 + budget) / np.mean(sps))
    return {"mode": mode, "processes": processes, "steps_per_s_each": [round(s, 2) for s in sps],
            "steps_per_s_total": round(sum(sps), 2), "reset_s": round(reset, 2),
            "episodes_per_hour_full_budget": round(eph, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero_goal")
    p.add_argument("--task_id", type=int, default=7)
    p.add_argument("--image_size", type=int, default=128)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--processes", default="1,2")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    import mujoco
    import robosuite

    env_line = (f"date={time.strftime('%Y-%m-%d')} host={platform.node()} cpus={os.cpu_count()} "
                f"load={os.getloadavg()[0]:.2f} mujoco={mujoco.__version__} robosuite={robosuite.__version__} "
                f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')} {args.suite}/{args.task_id} {args.image_size}px")
    print(env_line, flush=True)
    rows = []
    for mode in args.modes.split(","):
        for n in (int(x) for x in args.processes.split(",")):
            rows.append(measure(mode, n, args))
            print(json.dumps(rows[-1]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"environment": env_line, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Evaluate a served policy on LIBERO's own tasks (runs in LIBERO's venv; the policy runs behind
`python -m geovla_jax.serving.server --checkpoint=DIR` in ours).

    $LIBERO_PY -m geovla_jax.libero.evaluate --server=http://127.0.0.1:8000 --suite=libero_goal \\
        [--tasks=7] [--episodes_per_task=50] [--workers=2] [--strategy=open_loop --open_loop_steps=8] \\
        [--image_size=128] [--out=DIR]

Every (task, initial state k % 50) pair of the suite, as LIBERO's evaluation runs it: reset, LIBERO's
fixed initial state (`set_init_state`), 5 settle steps (zero motion, gripper open), then the policy until
LIBERO's own success or the suite's step budget (OpenVLA's and openpi's: spatial 220, object 280, goal 300,
libero_10 520, libero_90 400; settle steps not counted). Each step the server gets what our policy reads
(agentview RGB upright, metric depth, K, camera -> base, the state vector, the instruction), and the
returned chunk becomes actions through the execution strategy (serving/strategies.py), mapped to LIBERO's
OSC_POSE actions by libero/frames.py.

--workers env processes run episodes side by side; the workers whose strategy needs a chunk are queried
in one batched call (padded to --workers rows, so the server compiles one batch shape). The same JSON and
markdown tables as eval.py go to `<out>/<name>.json|.md` after every episode; a rerun with the same
settings resumes from that JSON.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from multiprocessing.connection import wait

import numpy as np

from geovla_jax.evaluation.reports import results_table, save_gif, write_report
from geovla_jax.libero import frames
from geovla_jax.libero.envs import EnvSpec, instruction_of
from geovla_jax.libero.progress import Progress
from geovla_jax.serving.client import PolicyClient
from geovla_jax.serving.strategies import make_strategy
from geovla_jax.sim import suites

SETTLE_STEPS = 5
SETTLE = np.array([0, 0, 0, 0, 0, 0, -1.0])
POLICY_KEYS = ("image", "depth", "camera_intrinsics", "camera_extrinsics", "state")
# what must match for a rerun to resume from a JSON (the rest, e.g. --workers, may change)
RESUME_KEYS = ("suite", "robosuite_task", "episodes_per_task", "tasks", "strategy", "open_loop_steps",
               "ensemble_horizon", "ensemble_alpha", "image_size", "max_steps", "seed")


# ---------------------------------------------------------------- the env processes

def env_process(conn, image_size: int, cameras: tuple):
    """Serve ('start', spec fields, init) -> frame after the settle steps, ('step', action) -> (frame,
    success) and ('close',) for one env at a time (rebuilt when the task changes)."""
    from geovla_jax.libero.envs import BridgeEnv

    env, inits = None, None
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            if msg[0] == "start":
                spec = EnvSpec(**msg[1], image_size=image_size, cameras=cameras)
                if env is None or env.spec != spec:
                    if env is not None:
                        env.close()
                    env = BridgeEnv(spec)
                    inits = env.init_states(suites.NUM_INITS)
                frame = env.reset_to(inits[msg[2] % len(inits)], render=False)
                for _ in range(SETTLE_STEPS):
                    frame, _ = env.step(SETTLE, render=False)
                conn.send(("frame", env.observe(), False))
            else:
                frame, success = env.step(msg[1])
                conn.send(("frame", frame, success))
    except Exception as e:  # noqa: BLE001 - the driver stops and reports it
        conn.send(("error", f"{type(e).__name__}: {e}", False))
    finally:
        if env is not None:
            env.close()


# ---------------------------------------------------------------- results

def results(settings: dict, pairs, done: dict, instructions: dict, max_steps: int, calls: int, wall: float,
            timing: dict | None = None) -> dict:
    """eval.py's result dict (reports.results_table reads it) over the finished pairs, plus `episodes_done`
    (what a resumed run skips) and `timing` (this run's env steps, seconds in server calls)."""
    finished = [p for p in pairs if p in done]
    success = np.array([done[p]["success"] for p in finished], bool)
    tasks = []
    for t in dict.fromkeys(p[0] for p in pairs):
        rows = [done[p] for p in finished if p[0] == t]
        wins = [r["length"] for r in rows if r["success"]]
        tasks.append(dict(task_id=t, instruction=instructions[t], episodes=len(rows), successes=len(wins),
                          success_rate=len(wins) / len(rows) if rows else 0.0,
                          mean_success_length=float(np.mean(wins)) if wins else None))
    name = settings["suite"] or f"robosuite_{settings['robosuite_task']}"
    return dict(suite=name, variation=None, episodes=len(finished), successes=int(success.sum()),
                success_rate=float(success.mean()) if len(success) else 0.0, max_steps=int(max_steps), tasks=tasks,
                policy_calls=int(calls), wall_s=round(wall, 2), episode_success=success.tolist(), settings=settings,
                episodes_done=[dict(task_id=p[0], init_id=p[1], **done[p]) for p in finished],
                complete=len(finished) == len(pairs), timing=timing or {})


def resumed(path: str, settings: dict) -> dict:
    """{(task, init): {success, length}} from an earlier run's JSON with the same settings ({} if none)."""
    import json

    if not os.path.exists(path):
        return {}
    with open(path) as f:
        old = json.load(f)
    before = old.get("settings", {})
    differ = [f"{k}={before.get(k)!r} (now {settings.get(k)!r})" for k in RESUME_KEYS if before.get(k) != settings.get(k)]
    if differ:
        raise ValueError(f"{path} was written with other settings: {', '.join(differ)}; give another --out, "
                         "or the same settings to resume")
    return {(e["task_id"], e["init_id"]): {"success": e["success"], "length": e["length"]} for e in old["episodes_done"]}


# ---------------------------------------------------------------- the loop

class Slot:
    """One env process and the episode it runs ('start': resetting and settling; 'step': acting)."""

    def __init__(self, conn):
        self.conn, self.strategy, self.phase = conn, None, "start"
        self.pair, self.frame, self.steps, self.waiting, self.frames = None, None, 0, False, None


def observation(rows: list, instructions: list, size: int) -> dict:
    """The server's batch from frames and their instructions, padded to `size` rows with the first."""
    rows, instructions = rows + [rows[0]] * (size - len(rows)), instructions + [instructions[0]] * (size - len(rows))
    obs = {k: np.stack([f[k] for f in rows]) for k in POLICY_KEYS}
    obs["instruction"] = instructions
    return obs


def evaluate(client, settings: dict, *, workers: int, out_dir: str, num_videos: int = 0) -> dict:
    """Run every pending pair; returns the result dict (also written to out_dir after each episode)."""
    suite, rtask = settings["suite"], settings["robosuite_task"]
    task_ids = settings["tasks"] if settings["tasks"] else list(range(len(suites.get_suite(suite)) if suite else 1))
    pairs = suites.episode_pairs(task_ids, settings["episodes_per_task"])
    max_steps = settings["max_steps"] or suites.MAX_STEPS.get(suite, 0)
    if not max_steps:
        raise ValueError("--max_steps is required for a robosuite task (LIBERO's suites have budgets)")
    name = suite or f"robosuite_{rtask}"
    done = resumed(os.path.join(out_dir, f"{name}.json"), settings)
    todo = [p for p in pairs if p not in done]
    spec_of = (lambda t: {"suite": suite, "task_id": t}) if suite else (lambda t: {"robosuite_task": rtask})
    instructions = {t: instruction_of(EnvSpec(**spec_of(t))) for t in task_ids}
    ctx = mp.get_context("spawn")          # no fork of a process that may hold an OpenGL context
    slots, procs = [], []
    for _ in range(min(workers, max(len(todo), 1))):
        here, there = ctx.Pipe()
        procs.append(ctx.Process(target=env_process, args=(there, settings["image_size"], ("agentview",)), daemon=True))
        procs[-1].start()
        slots.append(Slot(here))
    bar = Progress(len(pairs), name, done=len(pairs) - len(todo))
    calls, t0, steps, videos, server_s, finished = 0, time.time(), 0, {}, 0.0, [0]

    def report():
        wall = time.time() - t0
        timing = {"workers": len(slots), "env_steps": steps, "env_steps_per_s": round(steps / max(wall, 1e-9), 2),
                  "server_s": round(server_s, 2), "server_share": round(server_s / max(wall, 1e-9), 3),
                  "episodes": finished[0], "episodes_per_hour": round(3600 * finished[0] / max(wall, 1e-9), 1)}
        res = results(settings, pairs, done, instructions, max_steps, calls, wall, timing)
        write_report(out_dir, name, res, results_table(res))
        return res

    def start(slot):
        slot.pair = todo.pop(0) if todo else None
        if slot.pair is not None:
            slot.strategy = make_strategy(settings["strategy"], open_loop_steps=settings["open_loop_steps"],
                                          horizon=settings["ensemble_horizon"], alpha=settings["ensemble_alpha"])
            slot.steps, slot.waiting, slot.phase = 0, True, "start"
            slot.frames = [] if len(videos) < num_videos else None
            slot.conn.send(("start", spec_of(slot.pair[0]), slot.pair[1]))

    def receive(slot):
        kind, payload, success = slot.conn.recv()
        if kind == "error":
            raise RuntimeError(f"env process of task {slot.pair[0]}, init {slot.pair[1]}: {payload}")
        slot.frame, slot.waiting, slot.phase = payload, False, "step"
        if slot.frames is not None:
            slot.frames.append(payload["image"])
        if success or slot.steps >= max_steps:
            done[slot.pair] = {"success": bool(success), "length": int(slot.steps)}
            finished[0] += 1
            if slot.frames is not None:
                videos[slot.pair] = np.stack(slot.frames)
            res = report()
            bar.update(1, success=f"{res['success_rate']:.2f}",
                       **{"env steps/s": f"{steps / max(time.time() - t0, 1e-9):.1f}"})
            start(slot)

    try:
        for slot in slots:
            start(slot)
        while any(s.pair is not None for s in slots):
            # A round: every acting env answers (they take about as long); resetting ones join when ready.
            while any(s.waiting for s in slots):
                acting = any(s.waiting and s.phase == "step" for s in slots)
                if not acting and any(s.pair is not None and not s.waiting for s in slots):
                    break
                for conn in wait([s.conn for s in slots if s.waiting]):
                    receive(next(s for s in slots if s.conn is conn))
            ready = [s for s in slots if s.pair is not None and not s.waiting]
            need = [s for s in ready if s.strategy.needs_query()]
            chunks = {}
            if need:       # one batched call for every env that needs a chunk now
                obs = observation([s.frame for s in need], [instructions[s.pair[0]] for s in need], len(slots))
                tic = time.time()
                batch = client.act(obs, seed=settings["seed"] + calls)
                server_s += time.time() - tic
                calls += 1
                chunks = {id(s): batch[i:i + 1] for i, s in enumerate(need)}
            for s in ready:
                ours = s.strategy(lambda: chunks[id(s)])[0]
                s.conn.send(("step", frames.libero_action(ours, s.frame["ee_rot_base"], s.frame["base_rot"])))
                s.steps, s.waiting = s.steps + 1, True
                steps += 1
    finally:
        for slot in slots:
            try:
                slot.conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for proc in procs:
            proc.join(timeout=30)
        bar.close()
    res = report()
    for (t, k), clip in videos.items():
        save_gif(clip, os.path.join(out_dir, f"{name}_task{t}_init{k}.gif"))
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="http://127.0.0.1:8000", help="policy server URL")
    p.add_argument("--suite", default="", help="LIBERO suite")
    p.add_argument("--robosuite_task", default="", help="a robosuite task instead (Lift; needs --max_steps)")
    p.add_argument("--tasks", default="", help="comma-separated task ids (default: all of the suite)")
    p.add_argument("--episodes_per_task", type=int, default=50)
    p.add_argument("--workers", type=int, default=2, help="env processes")
    p.add_argument("--strategy", default="open_loop", choices=["open_loop", "ensemble"])
    p.add_argument("--open_loop_steps", type=int, default=8)
    p.add_argument("--ensemble_horizon", type=int, default=16)
    p.add_argument("--ensemble_alpha", type=float, default=0.1)
    p.add_argument("--image_size", type=int, default=128, help="camera resolution sent to the server")
    p.add_argument("--max_steps", type=int, default=0, help="step budget (0 = the suite's)")
    p.add_argument("--seed", type=int, default=0, help="the server's sampling seed of the first call")
    p.add_argument("--num_videos", type=int, default=0, help="episodes saved as GIF")
    p.add_argument("--out", default="libero_eval", help="output dir")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds one server call may take (compiles)")
    p.add_argument("--wait_s", type=float, default=120.0, help="seconds to wait for the server to come up")
    args = p.parse_args(argv)
    if bool(args.suite) == bool(args.robosuite_task):
        p.error("give --suite (LIBERO) or --robosuite_task")
    if args.suite and args.suite not in suites.SUITES:
        p.error(f"--suite must be one of {sorted(suites.SUITES)}")
    settings = {k: getattr(args, k) for k in RESUME_KEYS if k != "tasks"}
    settings["tasks"] = [int(t) for t in args.tasks.split(",") if t.strip()]
    client = PolicyClient(args.server, timeout=args.timeout)
    deadline = time.time() + args.wait_s
    while True:            # a server started beside this command is still loading its checkpoint
        try:
            meta = client.metadata()
            break
        except OSError as e:
            if time.time() >= deadline:
                print(f"no policy server at {args.server} after {args.wait_s:.0f} s ({e}); start one with "
                      f"`python -m geovla_jax.serving.server --checkpoint=DIR`", file=sys.stderr)
                return 2
            time.sleep(1.0)
    print(f"server: {meta}", file=sys.stderr)
    res = evaluate(client, settings, workers=args.workers, out_dir=args.out, num_videos=args.num_videos)
    print(results_table(res))
    print(f"wrote {os.path.join(args.out, res['suite'])}.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

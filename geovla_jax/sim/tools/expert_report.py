"""The scripted expert's success per task over LIBERO's 50 fixed initial states, as JSON and markdown.

    nice -n 19 python -m geovla_jax.sim.tools.expert_report --suite=libero_goal --out=runs/expert
    python -m geovla_jax.sim.tools.expert_report --suite=libero_90 --inits=10 --tasks=0,1,2   # a quick look
    python -m geovla_jax.sim.tools.expert_report --suite=libero_90 --robot=panda --batch=250 --tasks=33 --redo
    python -m geovla_jax.sim.tools.expert_report --readme=README.md     # README's tables from the committed reports

Rolls the expert (`expert.run`, the generator's noise) on every (task, initial state k < --inits) of
a suite, scene by scene in batches of --batch worlds, and writes `<out>/<suite>.json` (per task:
successes, episodes, mean length of the successful episodes, the failed initial states) and
`<out>/<suite>.md` (the table the README shows). No TensorFlow: it runs on the accelerator hosts too.
An existing JSON with the same settings is extended task by task, so a killed run resumes.

The full reports (all tasks x 50 initial states) are committed under `REPORTS` (small JSON files, not
shipped in the wheel); `--readme` rewrites the block between README's `<!-- expert tables -->` markers
with one table per suite from them.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from geovla_jax.shared.files import write_json
from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert, suites

REPORTS = os.path.join(os.path.dirname(suites.TABLE_PATH), "expert_report")   # sim/data/expert_report
BEGIN, END = "<!-- expert tables -->", "<!-- /expert tables -->"


def run_suite(suite: str, inits: int = suites.NUM_INITS, batch: int = 50, seed: int = 0, task_ids=None,
              image_size: int = 32, done: dict | None = None, on_task=None, robot: str = "hand") -> dict:
    """{task id: row} for the tasks of `suite` (rows of `done` are kept, not rerun)."""
    env = sim_env.make_env(suite, image_size=image_size, robot=robot)
    tasks = list(range(len(env.tasks))) if task_ids is None else list(task_ids)
    rows = dict(done or {})
    todo = [t for t in tasks if t not in rows]
    pairs = [(t, k) for t in todo for k in range(inits)]
    results = {t: {} for t in todo}
    key = jax.random.PRNGKey(seed)
    for b, ids in enumerate(env.scene_batches(pairs, batch)):
        t0 = time.time()
        chunk = [pairs[i] for i in ids]
        pad = batch - len(chunk)
        t_ids = np.array([p[0] for p in chunk] + [chunk[-1][0]] * pad)
        i_ids = np.array([p[1] for p in chunk] + [chunk[-1][1]] * pad)
        out = expert.run(env, t_ids, i_ids, jax.random.fold_in(key, b))
        for w, (t, k) in enumerate(chunk):
            results[t][k] = (bool(out["success"][w]), int(out["length"][w]))
        for t in dict.fromkeys(p[0] for p in chunk):
            if len(results[t]) == inits:
                ok = [k for k in range(inits) if results[t][k][0]]
                lengths = [results[t][k][1] for k in ok]
                rows[t] = dict(task_id=t, instruction=env.tasks[t].instruction, scene=env.tasks[t].scene,
                               episodes=inits, successes=len(ok), success_rate=len(ok) / inits,
                               mean_length=float(np.mean(lengths)) if lengths else None,
                               failed_inits=[k for k in range(inits) if not results[t][k][0]])
                if on_task is not None:
                    on_task(rows[t], time.time() - t0)
    return rows


def table(suite: str, rows: dict) -> str:
    """Markdown: one row per task in LIBERO's order (with its scene where the suite spans several), then
    the suite."""
    multi = len({r["scene"] for r in rows.values()}) > 1
    scene = " scene |" if multi else ""
    lines = [f"| {suite} |{scene} instruction | expert | steps |", "|---:|" + ("---|" if multi else "") + "---|---:|---:|"]
    for t in sorted(rows):
        r = rows[t]
        steps = f"{r['mean_length']:.0f}" if r["mean_length"] is not None else "–"
        where = f" {r['scene']} |" if multi else ""
        lines.append(f"| {t} |{where} {r['instruction']} | {r['successes']}/{r['episodes']} | {steps} |")
    total = sum(r["successes"] for r in rows.values())
    n = sum(r["episodes"] for r in rows.values())
    lines.append(f"| **all** |{' |' if multi else ''} {len(rows)} tasks | **{total}/{n} ({100 * total / max(n, 1):.1f}%)** | |")
    return "\n".join(lines) + "\n"


def load_report(path: str, suite: str) -> dict:
    """{task id: row} of a full report: every task of the suite, each over all 50 initial states."""
    with open(path) as f:
        report = json.load(f)
    rows = {int(k): v for k, v in report.get("tasks", {}).items()}
    missing = sorted(set(range(len(suites.get_suite(suite)))) - set(rows))
    if report.get("settings", {}).get("suite") != suite or missing:
        raise ValueError(f"{path}: not a full {suite} report (suite {report.get('settings', {}).get('suite')!r}, "
                         f"tasks missing: {missing})")
    short = [t for t, r in rows.items() if r["episodes"] != suites.NUM_INITS]
    if short:
        raise ValueError(f"{path}: tasks {short} ran fewer than {suites.NUM_INITS} initial states")
    return rows


def write_readme(readme: str, reports: str = REPORTS) -> str:
    """Rewrite README's expert-tables block with every suite's table from `reports`/<suite>.json."""
    with open(readme) as f:
        text = f.read()
    begin, end = text.find(BEGIN), text.find(END)
    if begin < 0 or end < begin:
        raise ValueError(f"{readme}: no {BEGIN} ... {END} block to rewrite")
    tables = [table(s, load_report(os.path.join(reports, f"{s}.json"), s)) for s in suites.SUITES]
    with open(readme, "w") as f:
        f.write(text[:begin + len(BEGIN)] + "\n" + "\n".join(tables) + text[end:])
    return readme


def resumed_rows(old: dict | None, settings: dict, redo=()) -> tuple[dict, dict, float]:
    """(rows kept in the file, rows not to rerun, seconds already spent) from a previous report `old` (None, or
    one with other settings: nothing resumes). A task named in `redo` runs again, but its old row stays in the
    file until the new one replaces it, so a --redo cut short by a time limit loses no task it did not reach."""
    if old is None or old.get("settings") != settings:
        return {}, {}, 0.0
    kept = {int(k): v for k, v in old["tasks"].items()}
    return kept, {k: v for k, v in kept.items() if k not in set(redo)}, old.get("wall_s", 0.0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=suites.SUITES)
    p.add_argument("--inits", type=int, default=suites.NUM_INITS, help="initial states per task (0..k-1)")
    p.add_argument("--batch", type=int, default=50, help="worlds stepped together")
    p.add_argument("--tasks", default="", help="comma-separated task ids (default: all)")
    p.add_argument("--redo", action="store_true",
                   help="run --tasks again even where the resumed report has them (after an expert change)")
    p.add_argument("--seed", type=int, default=0, help="expert-noise seed")
    p.add_argument("--robot", default="hand", choices=("hand", "panda"), help="the robot the expert drives")
    p.add_argument("--out", default=os.path.join("runs", "expert"))
    p.add_argument("--readme", default="", help="rewrite this README's expert tables from --reports, run nothing")
    p.add_argument("--reports", default=REPORTS, help="folder of the full <suite>.json reports for --readme")
    args = p.parse_args(argv)
    if args.readme:
        print(write_readme(args.readme, args.reports))
        return
    if not args.suite:
        p.error("--suite is required (or --readme)")
    if not 1 <= args.inits <= suites.NUM_INITS:
        p.error(f"--inits must be in [1, {suites.NUM_INITS}]")
    task_ids = [int(t) for t in args.tasks.split(",")] if args.tasks else None
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{args.suite}.json")
    settings = dict(suite=args.suite, inits=args.inits, seed=args.seed, batch=args.batch)
    if args.robot != "hand":                 # hand reports keep their settings (and so their resume key)
        settings["robot"] = args.robot
    if args.redo and not task_ids:
        p.error("--redo needs --tasks (the tasks to run again)")
    old = None
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
    kept, done, before = resumed_rows(old, settings, task_ids if args.redo else ())
    started = time.time()

    def save(rows):                          # wall_s adds up the runs that wrote this report
        rows = {k: rows[k] for k in sorted(rows, key=int)}      # task order whatever order they ran in
        write_json(path, dict(settings=settings, device=str(jax.devices()[0].device_kind), tasks=rows,
                              wall_s=round(before + time.time() - started, 1)))

    rows = dict(kept)

    def on_task(row, seconds):
        rows[row["task_id"]] = row
        save(rows)
        print(f"{args.suite}[{row['task_id']}] {row['successes']}/{row['episodes']} {row['instruction']}"
              f"{'  failed inits ' + str(row['failed_inits']) if row['failed_inits'] else ''}", flush=True)

    rows.update(run_suite(args.suite, args.inits, args.batch, args.seed, task_ids, done=done, on_task=on_task,
                          robot=args.robot))
    save(rows)
    text = table(args.suite, rows)
    with open(os.path.join(args.out, f"{args.suite}.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()

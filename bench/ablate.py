"""The paper's ablations (Table 4) and 3D-robustness study (Tables 6-9) at small scale, resumable.

    python bench/ablate.py --root=runs/ablate                          # all variants, seeds 0 and 1
    python bench/ablate.py --root=runs/ablate --variants=full,2d --robustness
    python bench/ablate.py --root=runs/ablate --report                 # tables from finished work only
    python bench/ablate.py --root=/tmp/a --base=tiny --steps=4 ...     # CPU smoke run (tests/test_ablate.py)

One suite, fixed seeds. The MJX expert generates the demonstrations once (kept as an .npz, so no
TensorFlow is needed: this runs on the accelerator hosts); every (variant, seed) trains from its own
work dir with `loop.train` and is evaluated closed loop on `--eval_episodes` episodes per task (the
suite's fixed initial states k % 50, as in the demonstrations: a test of the closed-loop skill), then
under the 3D variations for the variants named by `--robustness_variants`. Work is saved unit by unit
(checkpoints every `--ckpt_every` steps, one JSON per evaluation), so a killed or time-limited study
resumes where it stopped. Tables give success over all seeds' episodes with 95% Wilson intervals.

Layout under --root:
  data/<suite>_<px>px_<n>ep_seed<s>.npz   expert demonstrations
  runs/<variant>/seed<s>/                 train work dir (checkpoints/, metrics.jsonl, run.json)
  runs/<variant>/seed<s>/eval/<setting>.json   one evaluation: base, camera_15, height_L1, ...
  ablation.md, robustness.md              the tables
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import shlex
import sys
import time


# name -> (row label, config overrides); "full" is GeoVLA as the paper configures it.
VARIANTS = {
    "full": ("GeoVLA (PEN, EE anchor, RoPE, static MoE)", {}),
    "2d": ("2D baseline (no point branch)", {"model.use_point_branch": False}),
    "mlp": ("encoder: MLP (DP3)", {"model.pen.encoder": "mlp"}),
    "pointnet": ("encoder: PointNet", {"model.pen.encoder": "pointnet"}),
    "anchor_max": ("anchor: max", {"model.pen.anchor": "max"}),
    "anchor_mean": ("anchor: mean", {"model.pen.anchor": "mean"}),
    "pe_1d": ("position: learned 1D", {"model.pen.pos_encoding": "learned1d"}),
    "moe_none": ("action expert: no MoE", {"model.dit.routing": "none"}),
    "moe_dynamic": ("action expert: dynamic routing", {"model.dit.routing": "dynamic"}),
    "random": ("uniform random actions (no training)", {}),   # the floor every policy must clear
}
# Table 4's groups; the full model closes each group as the paper's shaded row.
GROUPS = (("(a) point encoder", ("mlp", "pointnet", "full")), ("(b) anchor token", ("anchor_max", "anchor_mean", "full")),
          ("(c) position encoding", ("pe_1d", "full")), ("(d) action expert", ("moe_none", "moe_dynamic", "full")),
          ("2D vs 3D", ("2d", "full")), ("reference", ("random",)))
ROBUSTNESS = ("height", "scale", "camera", "support")


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (sensible at 0 and n, unlike the normal one)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def applicable_tasks(tasks, kind: str) -> list[int]:
    """Indices of the tasks one variation kind can change (see sim/variations.py)."""
    from geovla_jax.sim import variations

    return [i for i, t in enumerate(tasks) if variations.applicable(t, kind)]


def settings(kind: str):
    """(setting name, variation dict or None) for every level of one kind; the base level is `base`."""
    from geovla_jax.sim import variations

    out = []
    for level in variations.levels(kind):
        is_base = level in ("base", 0, "with")
        out.append(("base" if is_base else f"{kind}_{level}", None if is_base else {"kind": kind, "level": level}))
    return out


def make_config(args, variant: str, seed: int):
    from geovla_jax.configs import libero

    c = libero.get_config(args.base)
    c.seed = seed
    c.model.vlm.checkpoint = "none"
    c.data.source = "in_memory"
    c.data.datasets = ((dataset_name(args), 1.0),)
    c.train.steps = args.steps
    c.train.global_batch = args.batch
    c.train.ckpt_every = args.ckpt_every
    c.train.log_every = max(1, min(50, args.steps))
    c.train.mesh.data, c.train.mesh.fsdp = 1, -1
    overrides = {}
    for item in args.set:
        key, value = item.split("=", 1)
        try:
            overrides[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            overrides[key] = value          # a bare string
    c.update_from_flattened_dict(overrides)  # the config is locked: an unknown key is a KeyError
    c.update_from_flattened_dict(VARIANTS[variant][1])
    return c


def dataset_name(args) -> str:
    return f"{args.suite}_{args.image_size}px_{args.train_episodes}ep_seed{args.data_seed}"


def load_or_generate_data(args, log) -> list:
    from geovla_jax.data import in_memory
    from geovla_jax.sim.tools import generate

    path = os.path.join(args.root, "data", dataset_name(args) + ".npz")
    if os.path.exists(path):
        return in_memory.load_episodes(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    t0, counts = time.time(), {}
    episodes = list(generate.expert_episodes(args.suite, args.train_episodes, image_size=args.image_size,
                                             batch=args.gen_batch, seed=args.data_seed, task_ids=args.tasks,
                                             progress=args.progress, counts=counts))
    in_memory.save_episodes(path, episodes)
    log(f"generated {counts['written']}/{counts['attempted']} expert episodes in {time.time() - t0:.0f}s -> {path}")
    return episodes


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def run_one(args, variant: str, seed: int, source, log) -> dict:
    """Train (or resume) and evaluate one (variant, seed); returns what was done in this call."""
    import jax

    from geovla_jax.training import loop
    from geovla_jax import checkpoints
    from geovla_jax import evaluation
    from geovla_jax.shared.files import write_json   # atomic: a killed study leaves no torn JSON
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.strategies import OpenLoop
    from geovla_jax.sim import env as sim_env
    from geovla_jax.sim import suites

    workdir = os.path.join(args.root, "runs", variant, f"seed{seed}")
    info_path = os.path.join(workdir, "run.json")
    info = _read_json(info_path) if os.path.exists(info_path) else {
        "variant": variant, "seed": seed, "device": str(jax.devices()[0].device_kind), "train_s": 0.0,
        "eval_s": {}}
    done = {"trained_steps": 0, "evaluations": 0}
    config = make_config(args, variant, seed)
    start = config.train.steps
    if variant != "random":
        ckpt = checkpoints.Checkpointer(workdir, config)
        start = ckpt.latest_step() or 0
        ckpt.close()
    if start < config.train.steps:
        log(f"[{variant} seed {seed}] training steps {start}..{config.train.steps}")
        t0 = time.time()
        # a function of the start step: an interrupted run resumes at its step without replaying the data
        data = (lambda start: source.batches(config.train.global_batch, seed=seed, start_step=start),
                source.statistics())
        _, last = loop.train(config, workdir, progress=args.progress, data=data)
        info["train_s"] += time.time() - t0
        info["final_loss"] = last.get("loss")
        done["trained_steps"] = config.train.steps - start
        write_json(info_path, info)

    wanted = [("base", None, args.tasks)]
    if args.robustness and variant in args.robustness_variants:
        for kind in args.kinds:
            ids = [i for i in applicable_tasks(suites.get_suite(args.suite), kind) if args.tasks is None or i in args.tasks]
            if ids:
                wanted += [(name, var, ids) for name, var in settings(kind) if name != "base"]
    missing = [w for w in wanted if not os.path.exists(os.path.join(workdir, "eval", f"{w[0]}.json"))]
    if not missing:
        return done
    policy = (evaluation.RandomPolicy(chunk=config.model.chunk, seed=seed) if variant == "random" else
              GeoVLAPolicy.load(workdir, seed=seed))
    env = sim_env.make_env(args.suite, image_size=args.image_size)
    for name, variation, task_ids in missing:
        t0 = time.time()
        res = evaluation.evaluate(policy, args.suite, episodes_per_task=args.eval_episodes, task_ids=task_ids,
                                  variation=variation, batch_size=args.eval_batch, env=env,
                                  strategy_fn=lambda: OpenLoop(args.open_loop), max_steps=args.max_steps or None,
                                  progress=args.progress)
        write_json(os.path.join(workdir, "eval", f"{name}.json"), res)
        info["eval_s"][name] = time.time() - t0
        write_json(info_path, info)
        done["evaluations"] += 1
        log(f"[{variant} seed {seed}] {name}: {res['successes']}/{res['episodes']} "
            f"({100 * res['success_rate']:.1f}%) in {time.time() - t0:.0f}s")
    return done


# ---------------------------------------------------------------- tables

def collect(root: str) -> dict:
    """{variant: {setting: {"successes", "episodes", "seeds": {seed: rate}}}} from the eval JSONs on disk."""
    out: dict = {}
    runs = os.path.join(root, "runs")
    for variant in sorted(os.listdir(runs)) if os.path.isdir(runs) else []:
        for seed_dir in sorted(os.listdir(os.path.join(runs, variant))):
            eval_dir = os.path.join(runs, variant, seed_dir, "eval")
            if not os.path.isdir(eval_dir):
                continue
            for fname in sorted(f for f in os.listdir(eval_dir) if f.endswith(".json")):
                res = _read_json(os.path.join(eval_dir, fname))
                cell = out.setdefault(variant, {}).setdefault(fname[:-5], {"successes": 0, "episodes": 0,
                                                                           "seeds": {}, "tasks": None})
                cell["successes"] += res["successes"]
                cell["episodes"] += res["episodes"]
                cell["seeds"][seed_dir] = res["success_rate"]
                cell["tasks"] = [t["task_id"] for t in res["tasks"]]
    return out


def _cell(cell) -> str:
    if not cell or not cell["episodes"]:
        return "–"
    lo, hi = wilson(cell["successes"], cell["episodes"])
    return f"{100 * cell['successes'] / cell['episodes']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def ablation_table(results: dict, suite: str) -> str:
    lines = [f"### Ablations on {suite} (success %, 95% Wilson interval; all seeds' episodes pooled)", "",
             "| group | variant | success | episodes | per seed |", "|---|---|---:|---:|---|"]
    for group, names in GROUPS:
        for name in names:
            cell = results.get(name, {}).get("base")
            seeds = ", ".join(f"{k}: {100 * v:.1f}" for k, v in sorted(cell["seeds"].items())) if cell else ""
            lines.append(f"| {group} | {VARIANTS[name][0]} | {_cell(cell)} | {cell['episodes'] if cell else 0} | "
                         f"{seeds} |")
    return "\n".join(lines) + "\n"


def robustness_tables(results: dict, suite: str, variants) -> str:
    blocks = []
    for kind in ROBUSTNESS:
        columns = settings(kind)
        if not any(name in results.get(v, {}) for v in variants for name, _ in columns if name != "base"):
            continue
        header = [str(var["level"]) if var else "base" for _, var in columns]
        lines = [f"### {kind} on {suite} (success %, 95% Wilson interval)", "",
                 "| variant | " + " | ".join(header) + " |", "|---|" + "---:|" * len(columns)]
        for v in variants:
            row = results.get(v, {})
            lines.append(f"| {VARIANTS[v][0]} | " + " | ".join(_cell(row.get(name)) for name, _ in columns) + " |")
        # The variation columns cover only the tasks it applies to; base covers the evaluated tasks.
        tasks = next((row[name]["tasks"] for v in variants for name, _ in columns
                      if name != "base" and name in (row := results.get(v, {}))), None)
        lines.append(f"\nvariation columns: tasks {tasks}; base: every evaluated task.")
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)


def write_reports(args) -> str:
    results = collect(args.root)
    text = ablation_table(results, args.suite)
    robust = robustness_tables(results, args.suite, args.robustness_variants)
    with open(os.path.join(args.root, "ablation.md"), "w") as f:
        f.write(text)
    with open(os.path.join(args.root, "robustness.md"), "w") as f:
        f.write(robust)
    return text + ("\n" + robust if robust else "")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True)
    p.add_argument("--base", default="small", help="configs/libero.py variant: small (GPU) or tiny (CPU)")
    p.add_argument("--suite", default="libero_object",
                   help="libero_object has the height, scale and camera variations (support: libero_spatial)")
    p.add_argument("--tasks", default="", help="comma-separated task ids (default: all)")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--ckpt_every", type=int, default=500)
    p.add_argument("--image_size", type=int, default=0, help="camera px (0 = the VLM's image size)")
    p.add_argument("--train_episodes", type=int, default=50, help="expert episodes per task")
    p.add_argument("--data_seed", type=int, default=0)
    p.add_argument("--gen_batch", type=int, default=64)
    p.add_argument("--eval_episodes", type=int, default=50, help="per task and setting, per seed")
    p.add_argument("--eval_batch", type=int, default=100)
    p.add_argument("--open_loop", type=int, default=8, help="actions executed per predicted chunk")
    p.add_argument("--max_steps", type=int, default=0, help="0 = the suite's horizon")
    p.add_argument("--robustness", action="store_true", help="also run the 3D variations")
    p.add_argument("--robustness_variants", default="full,2d")
    p.add_argument("--kinds", default=",".join(ROBUSTNESS), help="which 3D variations --robustness runs")
    p.add_argument("--set", action="append", default=[], help="extra config override key=value (repeatable)")
    p.add_argument("--report", action="store_true", help="only write the tables from finished work")
    p.add_argument("--no_progress", dest="progress", action="store_false")
    args = p.parse_args(argv)
    args.tasks = [int(t) for t in args.tasks.split(",")] if args.tasks else None
    args.variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    args.seeds = [int(s) for s in args.seeds.split(",") if s]
    args.robustness_variants = [v for v in args.robustness_variants.split(",") if v]
    args.kinds = [k for k in args.kinds.split(",") if k]
    if set(args.kinds) - set(ROBUSTNESS):
        p.error(f"--kinds must be among {ROBUSTNESS}, got {args.kinds}")
    if not args.image_size:
        from geovla_jax.configs import libero
        args.image_size = libero.get_config(args.base).model.vlm.image_size
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    os.makedirs(args.root, exist_ok=True)
    log_path = os.path.join(args.root, "ablate.log")

    def log(msg):
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
        print(line, flush=True)
        with open(log_path, "a") as f:
            f.write(line + "\n")

    done = {"trained_steps": 0, "evaluations": 0}
    if not args.report:
        from geovla_jax.data import in_memory

        log("command: " + shlex.join(sys.argv if argv is None else ["bench/ablate.py", *argv]))
        episodes = load_or_generate_data(args, log)
        source = in_memory.EpisodeSource(episodes, make_config(args, "full", 0), name=dataset_name(args))
        for seed in args.seeds:
            for variant in args.variants:
                one = run_one(args, variant, seed, source, log)
                for k in done:
                    done[k] += one[k]
    print(write_reports(args))
    return done


if __name__ == "__main__":
    main()

"""The embedded demo: generate -> train the tiny GeoVLA on CPU -> evaluate against random actions.

    python -m geovla_jax.demo                       # from the repo root; 10-14 min on 2 CPU cores, first run
    python -m geovla_jax.demo --workdir=runs/demo2  # a fresh training run (the dataset stays cached)

1. Expert demonstrations of two of LIBERO's `libero_goal` tasks (one layout, different goals: task 0
   "open the middle drawer of the cabinet", task 7 "turn on the stove"), rendered at 32 px, written once
   as an RLDS dataset under `--cache` (reused when present).
2. `loop.train` on it with the `tiny` config (same code paths as the 7B model, toy widths), resumable
   from `--workdir`.
3. Closed-loop MJX evaluation of the trained policy and of uniform random actions on the same episodes,
   printed as one markdown table and written as JSON/markdown under `<workdir>/eval`. The episodes start
   from the tasks' fixed initial states 0..11, which the demonstrations (states 0..47) also started from:
   this measures learning the skill closed loop, not generalisation to new layouts.
The demo's model is `configs/libero.py:tiny` with the changes in `demo_config` (each commented).
"""

from __future__ import annotations

import os
import sys
import time

from absl import app, flags


DEMO_SUITE = "libero_goal"
DEMO_TASKS = (0, 7)                 # LIBERO-Goal: open the middle drawer of the cabinet / turn on the stove
DATASET = "demo_goal"

_WORKDIR = flags.DEFINE_string("workdir", os.path.join("runs", "demo"), "Training work dir (a second run resumes).")
_CACHE = flags.DEFINE_string("cache", os.path.join("data_cache", "demo"), "Where the demo dataset is cached.")
_EPISODES = flags.DEFINE_integer("train_episodes", 48, "Expert episodes per task in the dataset.")
_STEPS = flags.DEFINE_integer("steps", 1200, "Training steps.")
_EVAL_EPISODES = flags.DEFINE_integer("eval_episodes", 12, "Evaluation episodes per task.")
_OPEN_LOOP = flags.DEFINE_integer("open_loop_steps", 4, "Actions executed per predicted chunk.")
_MAX_STEPS = flags.DEFINE_integer("max_steps", 120, "Control steps per evaluation episode (expert: ~50).")


def demo_config(data_dir: str, steps: int):
    """configs/libero.py:tiny reading the demo dataset at 32 px."""
    from geovla_jax.configs import libero

    c = libero.get_config("tiny")
    c.data.source = "rlds"
    c.data.data_dir = data_dir
    c.data.datasets = ((DATASET, 1.0),)
    c.data.shuffle_buffer = 4000
    c.model.pen.map_size = 32          # the 32 px depth image, one point per pixel
    c.model.dit.depth, c.model.dit.width, c.model.dit.heads = 3, 64, 4    # a little more action expert
    c.model.vlm.remat = False          # rematerialisation saves memory the tiny model does not need
    c.diffusion.repeated_steps = 4     # (t, eps) draws per frame: half the action-expert cost of 8
    c.model.state_dim = 8              # proprio condition token (ee pose + fingers), as the paper's ManiSkill2 runs
    c.data.features.model_state = ("steps/observation/state",)
    c.train.global_batch = 32
    c.train.steps = steps
    c.train.log_every = 50
    c.train.ckpt_every = 200
    return c


def ensure_dataset(cache: str, episodes_per_task: int) -> str:
    """Generate the expert dataset once; returns the TFDS data dir."""
    from geovla_jax.sim.tools import generate

    marker = os.path.join(cache, DATASET, f"complete_{episodes_per_task}")
    if os.path.exists(marker):
        print(f"[demo] dataset cached in {cache}")
        return cache
    if os.path.isdir(os.path.join(cache, DATASET)):
        import shutil
        shutil.rmtree(os.path.join(cache, DATASET))       # a partial or differently sized earlier run
    print(f"[demo] generating {episodes_per_task} expert episodes x {len(DEMO_TASKS)} tasks into {cache}")
    result = generate.generate(DEMO_SUITE, episodes_per_task, cache, name=DATASET, image_size=32, batch=32,
                               task_ids=list(DEMO_TASKS), image_encoding="png")
    print(f"[demo] wrote {result['written']} of {result['attempted']} expert episodes")
    with open(marker, "w") as f:
        f.write("ok\n")
    return cache


def main(argv):
    del argv
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from absl import logging as absl_logging
    absl_logging.set_verbosity(absl_logging.WARNING)
    t0 = time.time()
    data_dir = ensure_dataset(_CACHE.value, _EPISODES.value)
    t_data = time.time()

    workdir = _WORKDIR.value
    from geovla_jax.training import loop

    config = demo_config(os.path.abspath(data_dir), _STEPS.value)
    print(f"[demo] training the tiny GeoVLA for {config.train.steps} steps in {workdir}")
    _, last = loop.train(config, workdir)
    print(f"[demo] final loss {last.get('loss', float('nan')):.4f}")
    t_train = time.time()

    from geovla_jax import evaluation
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.strategies import OpenLoop
    from geovla_jax.sim import env as sim_env

    env = sim_env.make_env(DEMO_SUITE, image_size=32)
    policy = GeoVLAPolicy.load(workdir)
    kwargs = dict(episodes_per_task=_EVAL_EPISODES.value, task_ids=DEMO_TASKS, max_steps=_MAX_STEPS.value,
                  batch_size=len(DEMO_TASKS) * _EVAL_EPISODES.value, env=env, strategy_fn=lambda: OpenLoop(_OPEN_LOOP.value))
    out_dir = os.path.join(workdir, "eval")
    trained = evaluation.evaluate(policy, DEMO_SUITE, num_videos=2, video_dir=out_dir, **kwargs)
    random = evaluation.evaluate(evaluation.RandomPolicy(seed=0), DEMO_SUITE, **kwargs)
    t_eval = time.time()

    named = {"GeoVLA tiny (trained here)": trained, "random actions": random}
    table = evaluation.comparison_table(named, f"demo: {DEMO_SUITE} tasks {list(DEMO_TASKS)}, "
                                               f"{_EVAL_EPISODES.value} episodes each, {_MAX_STEPS.value} steps")
    table += "\n" + evaluation.results_table(trained, "GeoVLA tiny per task")
    evaluation.write_report(out_dir, "demo", {"trained": trained, "random": random}, table)
    print("\n" + table)
    print(f"[demo] time: data {t_data - t0:.0f} s, train {t_train - t_data:.0f} s, eval {t_eval - t_train:.0f} s, "
          f"total {t_eval - t0:.0f} s; results and GIFs in {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(app.run(main))

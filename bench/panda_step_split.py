"""Where one physics substep of the Panda's scenes spends its time: MJX's stages and the controller, each jitted
and vmapped over the worlds on its own, in a LIBERO scene after the scripted expert has brought the fingers
into contact.

    python bench/panda_step_split.py --suite=libero_goal --task=3 --worlds=16
    python bench/panda_step_split.py --worlds=64,256 --profile_dir=$OUT/trace --out=$OUT/split.json   # device
    python bench/panda_step_split.py --worlds=64,256 --cones=elliptic,pyramidal   # the same rows per cone type

Why: on an H100 the Panda's env step ran ~500 world control steps/s at 64 and at 256 worlds (BENCHMARKS.md),
no faster per world with more of them, so some stage's cost grows with the batch. Rows: the median wall
time of each stage for all the worlds, and of a whole substep (osc.substep) and a whole control step
(env.step, 25 substeps). The stages run on the same pre-stepped state, so their sum approximates a
substep but need not equal it (XLA fuses across stage boundaries in the whole one). `--profile_dir` also
writes a jax.profiler trace of a few env.step calls at the largest batch, to read kernel by kernel.

`--cones`: the scenes are compiled with each friction-cone type in turn (robosuite's is elliptic; ours
pyramidal, panda.CONE). MJX's
Newton step for elliptic cones assembles a dense [rows, rows] matrix contact by contact before J^T C J,
where pyramidal cones need only a diagonal, so the solve's cost per world differs most between the two.
"""

from __future__ import annotations

import argparse
import json

import mujoco

import common
import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from geovla_jax.shared import compiling
from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert, osc, panda, scene

CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}


def make_env(suite: str, task: int, cone: str):
    """The suite's Panda env with `task`'s scene compiled under `cone` (get_core's cache cleared first, so the
    core is built here and then served from the cache)."""
    load = scene.load_model

    def load_with_cone(spec):
        model = load(spec)
        model.opt.cone = CONES[cone]
        return model

    sim_env.get_core.cache_clear()
    scene.load_model = load_with_cone
    try:
        env = sim_env.make_env(suite, image_size=32, robot="panda")
        env.reset(jax.random.PRNGKey(0), np.array([task]), np.zeros(1, int))   # builds the core now
    finally:
        scene.load_model = load
    return env


def _stages(idx):
    """name -> (fn(model, data, controller state), whether it needs the velocity stage done first)."""
    return {
        "fwd_position (kinematics, collision)": lambda m, d, s: mjx.fwd_position(m, d),
        "fwd_velocity": lambda m, d, s: mjx.fwd_velocity(m, d),
        "controller torques (jac, full_m, solves)": lambda m, d, s: osc.torques(m, d, idx, s),
        "fwd_actuation + fwd_acceleration": lambda m, d, s: mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d)),
        "solve (constraints)": lambda m, d, s: mjx.solve(m, d),
        "euler": lambda m, d, s: mjx.euler(m, d),
        "whole substep (osc.substep)": lambda m, d, s: osc.substep(m, d, idx, s, jnp.array(1.0)),
    }


def split(env, task: int, n: int, warm_steps: int, iters: int) -> dict:
    state = env.reset(jax.random.PRNGKey(0), np.full(n, task), np.arange(n) % 50)
    core = env.core_of(state.scene)
    es, act = expert.init(jax.random.PRNGKey(1), n), expert.policy(core)
    for _ in range(warm_steps):
        action, es = act(state, es)
        state = env.step(state, action)
    models = compiling.jit(jax.vmap(core.world_model))(state.model)
    data = compiling.jit(jax.vmap(lambda m, d: mjx.fwd_velocity(m, mjx.fwd_position(m, d))))(models, state.data)
    row = {"worlds": n, "constraint_rows": int(data.efc_J.shape[1]), "nv": int(data.qvel.shape[1]),
           "contact_slots": int(data.contact.dist.shape[1]), "stages_ms": {}}
    for name, fn in _stages(core.index.robot).items():
        row["stages_ms"][name] = 1e3 * common.time_fn(compiling.jit(jax.vmap(fn)), models, data, state.controller,
                                                       iters=iters)
    row["control_step_ms"] = 1e3 * common.time_fn(env.step, state, action, iters=iters)
    return row, state, action


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_goal")
    p.add_argument("--task", type=int, default=3, help="task id in the suite (its scene is stepped)")
    p.add_argument("--worlds", default="16", help="comma-separated batch sizes")
    p.add_argument("--warm_steps", type=int, default=30, help="expert control steps before timing (contacts)")
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--cones", default=panda.CONE,
                   help=f"comma-separated friction cone types, of {sorted(CONES)} (default: the models')")
    p.add_argument("--profile_dir", default="", help="write a jax.profiler trace of env.step at the last batch")
    p.add_argument("--out", default="", help="optional JSON output path")
    args = p.parse_args(argv)
    print(common.environment(), flush=True)
    rows = []
    for cone in args.cones.split(","):
        env = make_env(args.suite, args.task, cone)
        for n in [int(w) for w in args.worlds.split(",")]:
            row, state, action = split(env, args.task, n, args.warm_steps, args.iters)
            row["cone"] = cone
            rows.append(row)
            print(f"{cone} cones, {n} worlds: {row['constraint_rows']} constraint rows, nv {row['nv']}, "
                  f"{row['contact_slots']} contact slots; control step {row['control_step_ms']:.1f} ms", flush=True)
            for name, ms in row["stages_ms"].items():
                print(f"  {name:42s} {ms:9.2f} ms", flush=True)
    if args.profile_dir:
        jax.block_until_ready(env.step(state, action))
        with jax.profiler.trace(args.profile_dir):
            for _ in range(3):
                state = jax.block_until_ready(env.step(state, action))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"environment": common.environment(), "suite": args.suite, "task": args.task, "rows": rows},
                      f, indent=1)


if __name__ == "__main__":
    main()

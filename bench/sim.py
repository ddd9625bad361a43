"""Simulator throughput on LIBERO's scenes: RGB-D frames/s of the tiled caster (and of `mjx.ray`,
--old_caster), MJX physics, and the compile cost of every scene.

    python bench/sim.py --batch_sizes=256,1024,4096 --image_size=224 --steps=5 --old_caster \
        --clutter=120 --clutter_batch_sizes=1024 --sweep=16:8:256,8:4:256 --sweep_batch=1024      # GPU
    python bench/sim.py --batch_sizes=8 --image_size=224 --old_caster --clutter=120 --no_physics  # CPU
    python bench/sim.py --batch_sizes=1,8,32 --image_size=224 --largest       # + the largest scene's rows
    python bench/sim.py --batch_sizes=1,8 --image_size=128 --largest --robots=hand,panda   # hand vs Panda
    nice -n 19 python bench/sim.py --compile --batch_sizes=8 --out=runs/sim_compile.json    # every scene

Rows print as they are measured (a time limit keeps what was printed), in this order:
  render   per batch size, --scene's worlds at reset (default libero_goal's scene, the demo's): frames/s
           of the caster `env.observe` uses and, with --old_caster, of the `mjx.ray` caster on the same
           worlds (worlds `--old_chunk` at a time under lax.map, so 4096 worlds fit), their ratio, and the
           caster's ray-primitive tests per ray;
  clutter  the same on a synthetic LIBERO-sized scene of --clutter plane/box/sphere/capsule geoms (one
           model, a camera yaw per world);
  physics  control steps/s (each `env.SUBSTEPS` physics steps) under the scripted expert's actions, and
           frames/s of step + render together; then single-threaded CPU MuJoCo on the same scene;
  largest  with --largest, render and physics rows of the scene with the most geoms (what rendering and
           collision pay for), to compare with --scene's;
  sweep    caster options (--sweep=tile:k_slots:chunk[:batch_tiles],...), --scene, --sweep_batch worlds.
--out is rewritten after every row.
Each function compiles once per shape, ahead of time (`jit(...).lower(...).compile()`), and the compile
time is printed, not timed; FLOPs are XLA's cost analysis of the compiled program (a while loop's body
counts once, so the tiled caster's figure is a lower bound; its tests per ray are counted exactly).

Compile mode (--compile) builds every scene's model and times, at the first batch size, the first call
(compile + run) and a second call of reset, step, observe (at --image_size), success and the expert
policy, then the step rate: what the 130 tasks cost in compiled models. Its --out JSON is rewritten
scene by scene, and a rerun with the same --out measures only the scenes still missing.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from geovla_jax.sim import camera, expert, layout, scene, suites
from geovla_jax.sim import env as sim_env


def _compile(fn, *args):
    """(compiled fn, seconds to compile, XLA's FLOPs estimate or nan)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    seconds = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return compiled, seconds, float((cost or {}).get("flops", np.nan))


def _timed(fn, args, repeats: int) -> float:
    """Seconds per call, after one untimed call."""
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


def clutter_mjcf(n_geoms: int = 120, seed: int = 0) -> str:
    """A tabletop of `n_geoms` primitives: floor and wall planes, a table, drawer cabinets, a capsule arm,
    boxes / spheres / capsules strewn on the table and a tenth of them parked on the floor below it."""
    rng = np.random.default_rng(seed)

    def f(v):
        return " ".join(f"{float(x):.4g}" for x in v)

    top = 0.8
    geoms = ['<geom type="plane" size="0 0 1" rgba=".5 .5 .5 1"/>',
             '<geom type="plane" size="2 1 1" pos="-1 0 1" zaxis="1 0 0" rgba=".8 .8 .7 1"/>',
             f'<geom type="box" size=".5 .6 .02" pos="0 0 {top - 0.02}" rgba=".6 .45 .3 1"/>']
    geoms += [f'<geom type="box" size=".02 .02 .38" pos="{0.45 * sx} {0.55 * sy} .38" rgba=".5 .4 .3 1"/>'
              for sx in (-1, 1) for sy in (-1, 1)]
    p = np.array([0.45, 0.0, top])
    for i in range(7):                                           # the arm, then a three-box gripper
        q = p + np.array([-0.07, 0.02 * (-1) ** i, 0.12 if i < 4 else -0.05])
        geoms.append(f'<geom type="capsule" fromto="{f(p)} {f(q)}" size=".035" rgba=".9 .9 .9 1"/>')
        p = q
    geoms += [f'<geom type="box" size=".01 .006 .03" pos="{f(p + [0, dy, -0.03])}" rgba=".2 .2 .2 1"/>'
              for dy in (-0.02, 0.0, 0.02)]
    for y in (-0.4, 0.0, 0.4):                                   # cabinets with three drawers and handles
        h = rng.uniform(0.1, 0.3)
        geoms.append(f'<geom type="box" size=".08 .12 {h / 2:.3f}" pos="-.35 {y} {top + h / 2:.3f}" '
                     'rgba=".55 .35 .2 1"/>')
        for k in range(3):
            z = top + h * (k + 0.5) / 3
            geoms.append(f'<geom type="box" size=".005 .11 {h / 7:.3f}" pos="-.265 {y} {z:.3f}" rgba=".7 .5 .3 1"/>')
            geoms.append(f'<geom type="box" size=".01 .03 .006" pos="-.25 {y} {z:.3f}" rgba=".2 .2 .2 1"/>')
    while len(geoms) < n_geoms:
        kind = ("box", "sphere", "capsule")[rng.integers(3)]
        s = rng.uniform(0.015, 0.05, 3)
        z = (0.3 if rng.random() < 0.1 else top) + s[2] + 0.002
        pos = np.append(rng.uniform([-0.25, -0.5], [0.35, 0.5]), z)
        size = s[:1] if kind == "sphere" else s[:2] if kind == "capsule" else s
        geoms.append(f'<geom type="{kind}" size="{f(size)}" pos="{f(pos)}" quat="{f(rng.normal(size=4))}" '
                     f'rgba="{f(np.append(rng.uniform(0.1, 1, 3), 1))}"/>')
    return ('<mujoco><asset><material name="m"/></asset><worldbody>' + "".join(geoms[:n_geoms])
            + '<body pos="5 5 -5"><joint type="slide"/><geom type="sphere" size="0.01" rgba="0 0 0 0"/></body>'
            + "</worldbody></mujoco>")


def _casters(mx, height, width, old_chunk, options):
    """(new, old): (data, sizes [N,G,3], rgba [N,G,4], K, cams [N,4,4]) -> (image, depth[, counters])."""
    def new(d, size, rgba, K, cams):
        image, depth, hits = camera.render_batch(mx, d, K, cams, height, width, geom_size=size, geom_rgba=rgba,
                                                 with_hits=True, **options)
        return image, depth, {k: v for k, v in hits.items() if k not in ("dist", "gid")}

    def old(d, size, rgba, K, cams):
        def one(a):
            d, size, rgba, K, cam = a
            return camera.render_mjx_ray(mx.replace(geom_size=size, geom_rgba=rgba), d, K, cam, height, width)
        return jax.lax.map(one, (d, size, rgba, K, cams), batch_size=min(old_chunk, cams.shape[0]))
    return new, old


def bench_render(mx, inputs, n, height, width, args, options=None, old=True):
    """Frames/s of the tiled caster (and of mjx.ray) on one batch of worlds: (row, compiled caster)."""
    new_fn, old_fn = _casters(mx, height, width, args.old_chunk, options or {})
    row = {"batch": n}
    new, row["compile_s"], row["flops_per_frame"] = _compile(new_fn, *inputs)
    row["frames_per_s"] = n / _timed(new, inputs, args.repeats)
    counts = {k: int(v) for k, v in jax.device_get(new(*inputs)[2]).items()}
    rays = n * height * width
    row.update(tests_per_ray=counts["computed_tests"] / rays, needed_per_ray=counts["active_tests"] / rays,
               rounds=counts["rounds"], batches=counts["batches"])
    if old and args.old_caster:
        fn, row["old_compile_s"], row["old_flops_per_frame"] = _compile(old_fn, *inputs)
        row["old_frames_per_s"] = n / _timed(fn, inputs, args.repeats)
        row["speedup"] = row["frames_per_s"] / row["old_frames_per_s"]
    for k in ("flops_per_frame", "old_flops_per_frame"):
        if k in row:
            row[k] /= n
    return row, new


def _print_render(kind, row, extra=""):
    old = (f"  old {row['old_frames_per_s']:>9.0f} f/s ({row['old_compile_s']:.0f} s compile, "
           f"{row['old_flops_per_frame'] / 1e6:.0f} MFLOP/frame)  x{row['speedup']:.1f}") if "speedup" in row else ""
    print(f"{kind:>8} {extra}{row['batch']:>6} worlds  {row['frames_per_s']:>9.0f} frames/s "
          f"({row['compile_s']:.0f} s compile, >= {row['flops_per_frame'] / 1e6:.0f} MFLOP/frame, "
          f"{row['tests_per_ray']:.1f} tests/ray computed, {row['needed_per_ray']:.1f} needed, "
          f"{row['rounds']} rounds, {row['batches']} batches){old}", flush=True)


def caster_inputs(core, state):
    """(data, sizes, rgba, K, cams) of a batch of worlds, as `env.observe` hands them to the caster."""
    fields = state.model
    n = fields.geom_size.shape[0]
    size = jax.vmap(lambda s: core.mx.geom_size.at[core.resizable].set(s))(fields.geom_size)
    rgba = jax.vmap(core.lit_rgba)(state.data, fields.geom_rgba)
    return state.data, size, rgba, jnp.broadcast_to(core.cam.intrinsics(), (n, 3, 3)), state.cam_to_base


def scene_env(name: str, image_size: int, robot: str = "hand"):
    """An Env of a suite holding scene `name`, and that scene's task ids in it."""
    for suite in suites.SUITES:
        env = sim_env.make_env(suite, image_size=image_size, robot=robot)
        ids = [i for i, t in enumerate(env.tasks) if t.scene == name]
        if ids:
            return env, np.array(ids)
    raise ValueError(f"unknown scene {name!r}; scenes: {sorted(suites.scenes())}")


def largest_scene() -> str:
    sizes = {name: scene.load_model(layout.scene_spec(name)).ngeom for name in suites.scenes()}
    return max(sizes, key=sizes.get)


def reset_worlds(env, tasks, n):
    """n worlds of the scene's tasks (cycled) at initial states 0, 1, ..."""
    return env.reset(jax.random.PRNGKey(0), tasks[np.arange(n) % len(tasks)], np.arange(n) % suites.NUM_INITS)


def env_inputs(env, tasks, n):
    """The scene's worlds at reset, as caster inputs."""
    state = reset_worlds(env, tasks, n)
    return jax.jit(caster_inputs, static_argnums=0)(env.core_of(state.scene), state)


def clutter_inputs(mx, n, image_size):
    spec = camera.CameraSpec(height=image_size, width=image_size, eye=(1.1, 0.0, 1.5), target=(-0.1, 0.0, 0.8))
    d = mjx.kinematics(mx, mjx.make_data(mx))
    d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), d)
    per_world = lambda x: jnp.broadcast_to(x, (n,) + x.shape)  # noqa: E731
    cams = jax.vmap(spec.extrinsics)(jnp.linspace(-40.0, 40.0, n))
    return d, per_world(mx.geom_size), per_world(mx.geom_rgba), per_world(spec.intrinsics()), cams


def bench_physics(env, tasks, n: int, steps: int, repeats: int, render) -> tuple[dict, object]:
    """Control steps/s under the expert's (precomputed) actions, and frames/s of step + render (the
    compiled caster of the render row: the same program `env.observe` runs); and the final state."""
    state0 = reset_worlds(env, tasks, n)
    core = env.core_of(state0.scene)
    es, act, state, actions = expert.init(jax.random.PRNGKey(1), n), expert.policy(core), state0, []
    for _ in range(steps):
        a, es = act(state, es)
        actions.append(a)
        state = env.step(state, a)

    def physics():
        s = state0
        for a in actions:
            s = env.step(s, a)
        return s.data.qpos

    inputs = jax.jit(caster_inputs, static_argnums=0)

    def with_render():
        s, frames = state0, None
        for a in actions:
            frames = render(*inputs(core, s))[1]
            s = env.step(s, a)
        return frames

    t_phys, t_both = _timed(physics, (), repeats), _timed(with_render, (), repeats)
    return {"batch": n, "steps_per_s": n * steps / t_phys, "frames_per_s_with_step": n * steps / t_both,
            "physics_substeps_per_s": n * steps * core.substeps / t_phys}, state


def bench_cpu_mujoco(core, state, seconds: float = 2.0) -> dict:
    """Single-threaded CPU MuJoCo on world 0 of `state` (its per-world model and state)."""
    m, d = core.mujoco_copy(state, 0)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            mujoco.mj_step(m, d)
        count += 100
    rate = count / (time.perf_counter() - start)
    return {"cpu_mujoco_physics_steps_per_s": rate, "cpu_mujoco_control_steps_per_s": rate / core.substeps}


def compile_costs(name: str, n: int, image_size: int) -> dict:
    """Seconds to build the model, first minus second call of each jitted function at batch n, step rate."""
    t0 = time.perf_counter()
    env, tasks = scene_env(name, image_size)
    core = env.core_of(name)
    _ = core.mx
    row = {"scene": name, "tasks": len(suites.scenes()[name]), "ngeom": core.model.ngeom, "nbody": core.model.nbody,
           "nv": core.model.nv, "contacts": len(collision_driver.make_condim(core.model)),
           "build_s": time.perf_counter() - t0}
    es, act, state = expert.init(jax.random.PRNGKey(1), n), expert.policy(core), {}
    zeros = np.zeros((n, 7), np.float32)

    def reset():
        state["s"] = reset_worlds(env, tasks, n)
        return state["s"].data.qpos
    calls = dict(reset=reset, step=lambda: env.step(state["s"], zeros).data.qpos,
                 observe=lambda: env.observe(state["s"])["depth"], success=lambda: env.success(state["s"]),
                 expert=lambda: act(state["s"], es)[0])
    for label, fn in calls.items():          # in this order: reset's first call makes the state
        t = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(fn())
        row[f"{label}_compile_s"] = first - (time.perf_counter() - t)
    row["steps_per_s"] = n / _timed(lambda: env.step(state["s"], zeros).data.qpos, (), 10)
    return row


def main_compile(sizes, image_size: int, out: str):
    device = jax.devices()[0]
    print(f"device: {device.device_kind}; batch {sizes[0]}, {image_size}px observe")
    print(f"{'scene':20} {'geoms':>5} {'cont':>4} {'build':>6} {'reset':>6} {'step':>6} {'observe':>7} "
          f"{'success':>7} {'expert':>6} {'steps/s':>8}", flush=True)
    rows = []
    if out and os.path.exists(out):          # resume: a killed run keeps the scenes it measured
        with open(out) as f:
            rows = [r for r in json.load(f).get("rows", []) if "steps_per_s" in r]
    for name in suites.scenes():
        if any(r["scene"] == name for r in rows):
            continue
        r = compile_costs(name, sizes[0], image_size)
        rows.append(r)
        if out:
            with open(out, "w") as f:
                json.dump({"device": str(device.device_kind), "batch": sizes[0], "image_size": image_size,
                           "rows": rows}, f, indent=2)
        print(f"{name:20} {r['ngeom']:>5} {r['contacts']:>4} {r['build_s']:>6.1f} {r['reset_compile_s']:>6.1f} "
              f"{r['step_compile_s']:>6.1f} {r['observe_compile_s']:>7.1f} {r['success_compile_s']:>7.1f} "
              f"{r['expert_compile_s']:>6.1f} {r['steps_per_s']:>8.0f}", flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=suites.get_suite("libero_goal")[0].scene,
                   help="LIBERO scene of the render / physics / sweep rows (default: libero_goal's)")
    p.add_argument("--largest", action="store_true", help="also render / physics rows of the largest scene")
    p.add_argument("--compile", action="store_true", help="only the compile and step cost of every scene")
    p.add_argument("--batch_sizes", default="1,8,32,64")
    p.add_argument("--image_size", type=int, default=64)
    p.add_argument("--steps", type=int, default=20, help="control steps per timed physics rollout")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per measurement")
    p.add_argument("--old_caster", action="store_true", help="also time the mjx.ray caster on the same worlds")
    p.add_argument("--old_chunk", type=int, default=128, help="worlds per lax.map step of the mjx.ray caster")
    p.add_argument("--clutter", type=int, default=0, help="geoms of a synthetic scene to render too (0: none)")
    p.add_argument("--clutter_batch_sizes", default="", help="worlds for the clutter rows (default: --batch_sizes)")
    p.add_argument("--sweep", default="", help="caster options tile:k_slots:chunk[:batch_tiles],... (--scene)")
    p.add_argument("--sweep_batch", type=int, default=0, help="worlds for the sweep (default: first batch size)")
    p.add_argument("--no_physics", action="store_true", help="render rows only")
    p.add_argument("--robots", default="hand", help="robots of the scene rows, e.g. hand,panda (rows of a "
                   "robot other than the hand are keyed '<robot>_render', '<robot>_physics', ...)")
    p.add_argument("--out", default="", help="optional JSON output path")
    args = p.parse_args()
    size, sizes = args.image_size, [int(n) for n in args.batch_sizes.split(",")]
    if args.compile:
        return main_compile(sizes, size, args.out)
    env, tasks = scene_env(args.scene, size)
    core = env.core_of(args.scene)
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}; scene {args.scene}: "
          f"{core.model.ngeom} geoms, nv={core.model.nv}; image {size}px; caster tile {camera.TILE}, "
          f"k_slots {camera.K_SLOTS}, chunk {camera.CHUNK}", flush=True)
    out = {"device": str(device.device_kind), "image_size": size, "scene": args.scene, "render": [], "clutter": [],
           "sweep": [], "physics": []}
    start = time.perf_counter()

    def save():
        if args.out:
            with open(args.out, "w") as f:
                json.dump(out, f, indent=2)

    def report(kind, row, extra=""):
        out.setdefault(kind, []).append(row)
        save()
        _print_render(kind, row, f"[{time.perf_counter() - start:4.0f} s] {extra}")

    def scene_rows(name, env, tasks, render_kind, physics_kind):
        """Render rows per batch size, then (unless --no_physics) physics rows and CPU MuJoCo."""
        core, casters, state = env.core_of(name), {}, None
        for n in sizes:
            row, casters[n] = bench_render(core.mx, env_inputs(env, tasks, n), n, size, size, args)
            report(render_kind, row)
        if args.no_physics:
            return
        for n in sizes:
            r, state = bench_physics(env, tasks, n, args.steps, args.repeats, casters[n])
            out.setdefault(physics_kind, []).append(r)
            save()
            print(f"{physics_kind:>8} [{time.perf_counter() - start:4.0f} s] {n:>6} worlds  {r['steps_per_s']:>9.0f} "
                  f"control steps/s ({r['physics_substeps_per_s']:.0f} physics steps/s), step + render "
                  f"{r['frames_per_s_with_step']:.0f} frames/s", flush=True)
        cpu = bench_cpu_mujoco(core, state)
        out[f"{physics_kind}_cpu_mujoco"] = cpu
        save()
        print(f"CPU MuJoCo (1 thread, {name}): {cpu['cpu_mujoco_physics_steps_per_s']:.0f} physics steps/s = "
              f"{cpu['cpu_mujoco_control_steps_per_s']:.0f} control steps/s", flush=True)

    robots = args.robots.split(",")
    for robot in robots:
        if robot == "hand":
            scene_rows(args.scene, env, tasks, "render", "physics")
        else:
            r_env, r_tasks = scene_env(args.scene, size, robot)
            scene_rows(args.scene, r_env, r_tasks, f"{robot}_render", f"{robot}_physics")
    if args.clutter:
        mx = mjx.put_model(mujoco.MjModel.from_xml_string(clutter_mjcf(args.clutter)))
        for n in [int(n) for n in args.clutter_batch_sizes.split(",")] if args.clutter_batch_sizes else sizes:
            report("clutter", bench_render(mx, clutter_inputs(mx, n, size), n, size, size, args)[0],
                   f"{args.clutter} geoms ")
    if args.largest:                         # the scene with the most geoms (libero_goal's own, today)
        name = largest_scene()
        big_env, big_tasks = (env, tasks) if name == args.scene else scene_env(name, size)
        big = big_env.core_of(name)
        out["largest_scene"] = dict(scene=name, ngeom=big.model.ngeom, nv=big.model.nv)
        print(f" largest: {name}, {big.model.ngeom} geoms, nv={big.model.nv}"
              f"{' = --scene: its rows are the render / physics rows' if name == args.scene else ''}", flush=True)
        if name != args.scene:
            for robot in robots:
                prefix = "" if robot == "hand" else f"{robot}_"
                r_env, r_tasks = (big_env, big_tasks) if robot == "hand" else scene_env(name, size, robot)
                scene_rows(name, r_env, r_tasks, f"{prefix}largest_render", f"{prefix}largest_physics")
    n = args.sweep_batch or sizes[0]
    for spec in filter(None, args.sweep.split(",")):
        options = dict(zip(("tile", "k_slots", "chunk", "batch_tiles"), map(int, spec.split(":"))))
        row = bench_render(core.mx, env_inputs(env, tasks, n), n, size, size, args, options, False)[0]
        report("sweep", dict(row, **options), " ".join(f"{k} {v}" for k, v in options.items()) + " ")


if __name__ == "__main__":
    main()

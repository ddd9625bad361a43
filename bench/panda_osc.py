"""Cost of the Panda's jitted OSC_POSE control step (sim/osc.py) on the standalone robot model (sim/panda.py:
the arm, the table plane, a free cube), per number of worlds and substep size; optionally its parity with a
robosuite rollout (the npz tests/libero_side/panda_osc_probe.py writes) at each substep size.

    python bench/panda_osc.py --worlds=1,64
    python bench/panda_osc.py --worlds=1,64 --variants=0.002:25,0.004:12,0.005:10 --parity=/tmp/rs.npz \
        --parity_in=/tmp/in.npz
    python bench/panda_osc.py --worlds=64 --jacobian=sparse

A variant is timestep:substeps (0.004 x 12 is a 48 ms control step, not 50: a ratio to compare cost, not a
timing LIBERO uses). Each row: compile seconds of the batched step (vmapped over the worlds, the model
shared), then the median wall time of one control step for all the worlds, control steps/s per world-step
and physics substeps/s. Worlds start at LIBERO's initial configuration and step a fixed random action
sequence (the same per world index). `--parity` replays that file's actions through one world of each
variant and prints the worst grip-site error against robosuite's trajectory.
"""

from __future__ import annotations

import argparse
import time

import common  # noqa: F401  (the persistent compilation cache, before jax)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from geovla_jax.sim import osc, panda


def _model(timestep, jacobian):
    m = panda.load_test_model(box=True, timestep=timestep)
    m.opt.jacobian = {"dense": mujoco.mjtJacobian.mjJAC_DENSE, "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}[jacobian]
    return m


def _reset(m, mx, idx, n, start=panda.INIT_QPOS):
    prepare = osc.jit(jax.vmap(lambda d: (mjx.kinematics(mx, d), osc.init_state(mx, d, idx))))
    d = mjx.make_data(mx).replace(qpos=jnp.asarray(panda.initial_qpos(m, idx, start), jnp.float32))
    return prepare(jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), d))


def time_variant(timestep, substeps, n, jacobian, steps):
    m = _model(timestep, jacobian)
    idx = panda.index(m)
    mx = mjx.put_model(m)
    cfg = osc.OscConfig(substeps=substeps)
    d, s = _reset(m, mx, idx, n)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n, 7)).astype(np.float32)
    fn = jax.vmap(lambda d, s, a: osc.control_step(mx, d, s, a, idx=idx, cfg=cfg))
    t0 = time.perf_counter()
    compiled = osc.jit(fn).lower(d, s, jnp.asarray(actions[0])).compile()
    compile_s = time.perf_counter() - t0
    d, s = compiled(d, s, jnp.asarray(actions[0]))          # warm-up
    jax.block_until_ready(d.qpos)
    times = []
    for a in actions:
        t0 = time.perf_counter()
        d, s = compiled(d, s, jnp.asarray(a))
        jax.block_until_ready(d.qpos)
        times.append(time.perf_counter() - t0)
    sec = float(np.median(times))
    finite = bool(np.isfinite(np.asarray(d.qpos)).all())
    return dict(timestep=timestep, substeps=substeps, worlds=n, jacobian=jacobian, compile_s=compile_s,
                step_ms=1000 * sec, world_steps_per_s=n / sec, substeps_per_s=n * substeps / sec, finite=finite)


def parity_variant(timestep, substeps, jacobian, rs, inp):
    m = _model(timestep, jacobian)
    idx = panda.index(m)
    mx = mjx.put_model(m)
    step = osc.jit_control_step(idx, osc.OscConfig(substeps=substeps))
    d, s = _reset(m, mx, idx, 1, inp["start"])
    d, s = jax.tree.map(lambda x: x[0], (d, s))
    pos, rot = [], []
    for a in inp["actions"]:
        d, s = step(mx, d, s, jnp.asarray(a, jnp.float32))
        pos.append(np.asarray(d.site_xpos[idx.site] - d.xpos[idx.base_body]))
        rot.append(np.asarray(d.site_xmat[idx.site]).reshape(3, 3))
    pos, rot = np.array(pos), np.array(rot)
    err_mm = 1000 * np.linalg.norm(pos - rs["pos"][1:], axis=1)
    cos = (np.einsum("tij,tij->t", rot, rs["rot"][1:]) - 1) / 2
    err_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return dict(timestep=timestep, substeps=substeps, max_mm=float(err_mm.max()), max_deg=float(err_deg.max()),
                final_mm=float(err_mm[-1]))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--worlds", default="1,64")
    p.add_argument("--variants", default="0.002:25", help="timestep:substeps,...")
    p.add_argument("--jacobian", default="sparse", choices=("dense", "sparse"),
                   help="MJX mass matrix layout (env.get_core uses sparse on CPU)")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--parity", default="", help="robosuite rollout npz (panda_osc_probe.py's OUT)")
    p.add_argument("--parity_in", default="", help="its IN npz (start, actions)")
    args = p.parse_args()
    print(common.environment(), f"mujoco={mujoco.__version__}", flush=True)
    variants = [(float(v.split(":")[0]), int(v.split(":")[1])) for v in args.variants.split(",")]
    for timestep, substeps in variants:
        for n in map(int, args.worlds.split(",")):
            r = time_variant(timestep, substeps, n, args.jacobian, args.steps)
            print(f"dt={timestep * 1000:g}ms x{substeps} worlds={n:4d} jacobian={args.jacobian}: compile "
                  f"{r['compile_s']:.1f}s, step {r['step_ms']:.1f} ms, {r['world_steps_per_s']:.0f} world-steps/s, "
                  f"{r['substeps_per_s']:.0f} substeps/s, finite={r['finite']}", flush=True)
    if args.parity:
        rs, inp = np.load(args.parity), np.load(args.parity_in)
        for timestep, substeps in variants:
            r = parity_variant(timestep, substeps, args.jacobian, rs, inp)
            print(f"parity dt={timestep * 1000:g}ms x{substeps}: max {r['max_mm']:.2f} mm, {r['max_deg']:.2f} deg, "
                  f"final {r['final_mm']:.2f} mm", flush=True)


if __name__ == "__main__":
    main()

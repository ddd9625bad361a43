"""GeoVLA train-step throughput and MFU on one accelerator (synthetic batches, bf16 compute), per variant.

  python bench/train_step.py --variant=paper --llm_layers=4 --batch=32 --budget_s=540 \
      --variants=base,model.vlm.remat_policy=dots_with_no_batch_dims_saveable,model.attention=xla
  python bench/train_step.py --variant=paper --freeze_vision --freeze_llm --batch=8 --variants=base,model.vlm.remat=False
  python bench/train_step.py --variant=tiny --batch=8          # CPU smoke run

A variant is `base` or `:`-separated config overrides (full paths), comma between variants; each is built,
compiled and timed in turn in this process, its row printed as soon as measured; rows past --budget_s are
skipped. MFU = analytic model FLOPs (geovla_jax.training.flops) / step time / peak, against the card's spec sheet
peak (989 TFLOP/s dense bf16 for H100/H200) and, with --peak, the matmul peak measured in the same run.
--profile_dir writes a jax.profiler trace of 3 steps of the first variant there.
"""

import argparse
import gc
import time

import common


def add_config_args(ap):
    """The flags `make_config` reads (shared with bench/train_components.py)."""
    ap.add_argument("--variant", default="paper")
    ap.add_argument("--llm_layers", type=int, default=0, help="override the LLM depth (0 = config)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--freeze_vision", action="store_true")
    ap.add_argument("--freeze_llm", action="store_true")
    ap.add_argument("--repeated_steps", type=int, default=0)
    ap.add_argument("--budget_s", type=float, default=1e9, help="start no row after this many seconds")


def make_config(args, overrides: dict):
    from geovla_jax.configs import libero
    config = libero.get_config(args.variant)
    config.model.vlm.checkpoint = "none"
    if args.llm_layers:
        config.model.vlm.llm.depth = args.llm_layers
    config.model.vlm.freeze_vision = args.freeze_vision
    config.model.vlm.freeze_llm = args.freeze_llm
    if args.repeated_steps:
        config.diffusion.repeated_steps = args.repeated_steps
    config.train.global_batch = args.batch
    config.train.mesh.data, config.train.mesh.fsdp = 1, 1
    config.update_from_flattened_dict(overrides)
    return config


def measure_step(config, steps: int, profile_dir: str = ""):
    """Build the Trainer on one device, random state, compile, time `steps` steps dispatched back to back.
    Returns dict(step_s, compile_s, loss, params)."""
    import jax
    import numpy as np
    from geovla_jax.shared import parallel
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.training.trainer import Trainer

    b = config.train.global_batch
    mesh = parallel.make_mesh(config.train.mesh, jax.devices()[:1])
    batches = [synthetic_batch(config, b, seed=i) for i in range(2)]
    trainer = Trainer(config, mesh)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(trainer.abstract_state.params))
    state = common.random_train_state(trainer)   # not trainer.init_state: that compiles the whole init
    device_batches = [trainer.global_batch(x) for x in batches]
    t0 = time.perf_counter()
    state, metrics = trainer.step(state, device_batches[0])
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    for i in range(2):  # warm-up
        state, metrics = trainer.step(state, device_batches[i % 2])
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for i in range(steps):   # no host sync between steps, as in the training loop
        state, metrics = trainer.step(state, device_batches[i % 2])
    jax.block_until_ready(metrics)
    step_s = (time.perf_counter() - t0) / steps
    if profile_dir:
        with jax.profiler.trace(profile_dir):
            for i in range(3):
                state, metrics = trainer.step(state, device_batches[i % 2])
            jax.block_until_ready(metrics)
    return dict(step_s=step_s, compile_s=compile_s, loss=float(metrics["loss"]), params=n_params)


def main():
    ap = argparse.ArgumentParser()
    add_config_args(ap)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--variants", default="base", help="comma-separated; each `base` or a:b=c:... overrides")
    ap.add_argument("--peak", action="store_true", help="also measure the matmul peak (common.matmul_probe)")
    ap.add_argument("--no_peak", action="store_true", help=argparse.SUPPRESS)   # the old default; kept for scripts
    ap.add_argument("--profile_dir", default="")
    args = ap.parse_args()

    import jax
    from geovla_jax.training import flops

    budget = common.Budget(args.budget_s)
    print(common.environment(), flush=True)
    spec = common.spec_peak_tflops()
    for i, variant in enumerate(args.variants.split(",")):
        if budget.spent():
            print(f"variant={variant}: skipped (budget spent)", flush=True)
            continue
        overrides = {} if variant == "base" else common.parse_overrides(variant)
        config = make_config(args, overrides)
        try:
            r = measure_step(config, args.steps, args.profile_dir if i == 0 else "")
        except Exception as e:   # e.g. out of memory without remat: report it, go on with the next variant
            print(f"variant={variant}: failed: {type(e).__name__}: {str(e)[:400]}", flush=True)
            gc.collect()
            continue
        model_flops = flops.train_step_flops(config)
        achieved = model_flops / r["step_s"] / 1e12
        m = config.model
        print(f"variant={variant} llm_layers={m.vlm.llm.depth} params={r['params'] / 1e9:.3f}B batch={args.batch} "
              f"repeated_steps={config.diffusion.repeated_steps} freeze_vision={m.vlm.freeze_vision} "
              f"freeze_llm={m.vlm.freeze_llm} attention={m.attention} remat={m.vlm.remat}/{m.vlm.remat_policy}"
              f"/vision={m.vlm.remat_vision}", flush=True)
        line = (f"  step {r['step_s'] * 1e3:.1f} ms, {args.batch / r['step_s']:.1f} samples/s, loss {r['loss']:.4f}, "
                f"compile {r['compile_s']:.1f}s; model {model_flops / 1e12:.2f} TFLOP/step -> {achieved:.1f} TFLOP/s")
        if spec:
            line += f" = MFU {achieved / spec:.1%} of spec {spec:.0f}"
        print(line + f"; peak device memory {common.peak_memory_gib():.1f} GiB", flush=True)
        gc.collect()
    if args.peak and jax.default_backend() != "cpu" and not budget.spent():
        peak, _ = common.matmul_probe()
        print(f"matmul peak measured {peak:.0f} TFLOP/s (rows above: MFU of measured = TFLOP/s / {peak:.0f})")


if __name__ == "__main__":
    main()

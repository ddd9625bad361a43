"""Steady-state latency of the jitted `act` (VLM + PEN + DDIM + CFG), per variant of the inference form.

  python bench/inference.py --variant=paper --batches=1,8 --components --budget_s=540     # 7B, bf16
  python bench/inference.py --variant=paper --batches=1 --forms=tuned:attention=xla,tuned:inference.ddim_loop=fori
  python bench/inference.py --variant=tiny --batches=1,2 --components --component_batches=1,2  # CPU smoke run

A form is a preset plus `:`-separated overrides of config.model (comma between forms):
  training_form  the layout the policy used to run: scanned VLM layers, unfused projections, a fori DDIM
                 loop, XLA attention (bf16 weights cast once, as in every form)
  tuned          config.model.inference as configured (unrolled layers, fused projections, unrolled
                 DDIM) with config.model.attention (auto: cuDNN flash attention where it applies)
For each form and batch size it prints, as soon as measured: the device time of the whole jitted act
(inputs already on the device), with --components the device time of the VLM prefill, the PEN (with its
point map, made from depth as in act) and the DDIM loop (20 DiT passes under guidance) timed alone, and
the whole `policy.act(obs)` call (host-side validation, tokenization, both transfers) after warm-up
calls, as a median. Random weights (timing does not depend on their values). Rows past --budget_s are
skipped, not started.
"""

import argparse
import time

import common

PRESETS = {
    "training_form": {"attention": "xla", "inference.scan_layers": True, "inference.fuse_projections": False,
                      "inference.ddim_loop": "fori"},
    "tuned": {},
}


def random_observation(config, batch, seed=0):
    import numpy as np
    from geovla_jax.shared import geometry
    rng = np.random.default_rng(seed)
    size = config.model.vlm.image_size
    cam = np.asarray(geometry.look_at((0.0, -0.8, 0.9), (0.0, 0.0, 0.0)))
    return {
        "image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "depth": rng.uniform(0.5, 1.5, (batch, size, size)).astype(np.float32),
        "camera_intrinsics": np.broadcast_to(np.asarray(geometry.intrinsics_from_fov(size, size, 60.0)),
                                             (batch, 3, 3)).copy(),
        "camera_extrinsics": np.broadcast_to(cam, (batch, 4, 4)).copy(),
        "state": np.concatenate([rng.uniform(-0.2, 0.2, (batch, 6)), np.zeros((batch, 2))], 1).astype(np.float32),
        "instruction": ["pick up the black bowl and place it on the plate"] * batch,
    }


def form_config(base, form: str):
    """The config of a form 'preset[:key=value...]' (keys relative to config.model)."""
    name, _, rest = form.partition(":")
    if name not in PRESETS:
        raise SystemExit(f"--forms: unknown preset {name!r}; have {sorted(PRESETS)}")
    config = base.copy_and_resolve_references()
    overrides = dict(PRESETS[name], **common.parse_overrides(rest))
    config.update_from_flattened_dict({f"model.{k}": v for k, v in overrides.items()})
    return config


def component_fns(policy):
    """Jitted (params, batch of the batch form) -> output of the VLM prefill, the PEN (with the point map it
    reads, made from the batch's depth as in `act`), and the DDIM loop from given features."""
    import jax
    import jax.numpy as jnp
    from geovla_jax.shared import transforms
    from geovla_jax.models.geovla import actions_from_features, inference_modes
    from geovla_jax.models.prismatic import image_to_pixel_values

    model, config = policy.model, policy.model_config

    def vlm(params, batch):
        return model.apply(params, image_to_pixel_values(batch["image"]), batch["input_ids"],
                           batch["attention_mask"], method=lambda m, *a: m.vlm(*a, right_padded=True)["cognition"])

    def pen(params, batch):
        inputs = transforms.model_inputs(batch, config, xp=jnp)
        return model.apply(params, inputs["points"], inputs["point_valid"], method=lambda m, *a: m.point_encoder(*a))

    def ddim(params, batch):
        b = batch["image"].shape[0]
        f_vl = jnp.zeros((b, config.model.vlm.llm.width), config.model.compute_dtype)
        f_geo = jnp.zeros((b, config.model.pen.width), config.model.compute_dtype)
        return actions_from_features(model, params, f_vl, f_geo, inference_modes(config, b), jax.random.PRNGKey(0),
                                     config, policy.num_steps, policy.cfg_scale)

    fns = {"vlm": vlm, "ddim": ddim}
    if config.model.use_point_branch:
        fns["pen"] = pen
    return {k: jax.jit(f) for k, f in fns.items()}


def run_form(args, base, params, form, batches, budget):
    """Build the policy of one form and print its rows (see the module docstring)."""
    import jax
    from geovla_jax.training import flops
    from geovla_jax.data.synthetic import synthetic_batch, synthetic_statistics
    from geovla_jax.serving.policy import GeoVLAPolicy

    config = form_config(base, form)
    t0 = time.perf_counter()
    policy = GeoVLAPolicy(config, params, synthetic_statistics(config))
    jax.block_until_ready(policy.params)
    m = policy.model_config.model
    print(f"form={form}: attention={m.attention} scan_layers={m.vlm.scan_layers} fused={m.fused} "
          f"ddim_loop={m.inference.ddim_loop} weights={common.dtype_summary(policy.params)} "
          f"(built in {time.perf_counter() - t0:.1f}s)", flush=True)
    parts = component_fns(policy) if args.components else {}
    for b in batches:
        if budget.spent():
            print(f"form={form} batch={b}: skipped (budget spent)")
            continue
        obs = random_observation(config, b)
        inputs = jax.device_put(policy.prepare(obs, seed=1))
        t0 = time.perf_counter()
        jax.block_until_ready(policy._act(policy.params, inputs))
        compile_s = time.perf_counter() - t0
        device_s = common.time_fn(policy._act, policy.params, inputs, warmup=3, iters=args.iters)
        host_s = common.time_host(lambda: policy.act(obs), warmup=3, iters=max(5, args.iters // 2))
        tflops = flops.act_flops(config, b) / device_s / 1e12
        print(f"form={form} batch={b:3d} act device {device_s * 1e3:8.2f} ms  act() incl. host "
              f"{host_s * 1e3:8.2f} ms  {b / device_s:8.1f} chunks/s  {tflops:6.1f} TFLOP/s  "
              f"(compile {compile_s:.1f}s)", flush=True)
        if parts and b in args.component_batch_list and not budget.spent():
            batch = jax.device_put(synthetic_batch(config, b))
            times = {k: common.time_fn(f, policy.params, batch, warmup=2, iters=args.iters)
                     for k, f in parts.items()}
            print(f"form={form} batch={b:3d} alone: " + "  ".join(f"{k} {t * 1e3:.2f} ms" for k, t in times.items())
                  + f"  (sum {sum(times.values()) * 1e3:.2f} ms)", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="paper")
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--forms", default="training_form,tuned", help="comma-separated forms (see the docstring)")
    ap.add_argument("--components", action="store_true", help="also time the VLM, PEN and DDIM loop alone")
    ap.add_argument("--component_batches", default="1", help="the batch sizes of the --components rows")
    ap.add_argument("--steps", type=int, default=0, help="DDIM steps (0 = config)")
    ap.add_argument("--param_dtype", default="float32",
                    help="dtype of the random params handed to the policy (float32: what a checkpoint restores)")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--budget_s", type=float, default=1e9, help="start no row after this many seconds")
    args = ap.parse_args()
    args.component_batch_list = [int(x) for x in args.component_batches.split(",")]

    import gc
    import jax
    import numpy as np
    from geovla_jax.configs import libero

    budget = common.Budget(args.budget_s)
    print(common.environment())
    base = libero.get_config(args.variant)
    base.model.vlm.checkpoint = "none"
    if args.steps:
        base.diffusion.num_inference_steps = args.steps
    t0 = time.perf_counter()
    params = common.random_params(base, dtype=args.param_dtype)   # a fill program, not the model's init
    jax.block_until_ready(params)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    print(f"variant={args.variant} params={n_params / 1e9:.3f}B given as {args.param_dtype} "
          f"compute={base.model.compute_dtype} ddim_steps={base.diffusion.num_inference_steps} "
          f"cfg_scale={base.model.cfg_scale} random params {time.perf_counter() - t0:.1f}s", flush=True)
    batches = [int(x) for x in args.batches.split(",")]
    for form in args.forms.split(","):
        if budget.spent():
            print(f"form={form}: skipped (budget spent)")
            continue
        try:
            run_form(args, base, params, form, batches, budget)
        except Exception as e:   # e.g. a kernel this card or library lacks: report it, go on with the next form
            print(f"form={form}: failed: {type(e).__name__}: {str(e)[:400]}", flush=True)
        gc.collect()
    print(f"peak device memory {common.peak_memory_gib():.1f} GiB")


if __name__ == "__main__":
    main()

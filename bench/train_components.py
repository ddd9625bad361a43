"""Where a train step's time goes: each GeoVLA component's fwd+bwd timed alone against its analytic FLOPs.

  python bench/train_components.py --variant=paper --llm_layers=4 --batch=32 --budget_s=540
  python bench/train_components.py --variant=paper --freeze_vision --freeze_llm --batch=8
  python bench/train_components.py --variant=tiny --batch=4 --llm_layers=1      # CPU smoke run

Components, each one jit over random float32 params with the training config's compute dtype, remat and
attention kernel, differentiated only where the train step is (flops.train_components_flops):
  vision     DINOv2 ‖ SigLIP on the images: fwd+bwd to their params, fwd only when frozen
  llm        projector + LLM from given patch features: fwd+bwd to the projector (and the LLM unless frozen)
  pen        the point map from the batch's depth (as the step makes it), then the point encoder:
             fwd+bwd to its params
  dit        the action expert on B x repeated_steps draws: fwd+bwd to its params and to F_VL, F_P
  optimizer  global-norm clip + AdamW over the trainable params (no model FLOPs; memory-bound)
MFU = FLOPs / time / spec peak. The sum of the rows against `bench/train_step.py`'s step time (same flags)
shows what the whole step loses or gains beyond its parts (overlap, the finiteness check, host gaps).
"""

import argparse

import common


def component_fns(config, params, batch):
    """{name: (jitted fn, args)} for the components above, from a batch of the batch form (batch.py); each
    fn returns what the train step would compute (gradients or, for a frozen forward-only part, the
    activations)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from geovla_jax.models import diffusion
    from geovla_jax.shared import transforms
    from geovla_jax.models.geovla import GeoVLA
    from geovla_jax.models.prismatic import image_to_pixel_values
    from geovla_jax.training.optimizer import make_optimizer, trainable_mask

    model = GeoVLA(config.model)
    v, p = config.model.vlm, params["params"]
    b, r = batch["image"].shape[0], config.diffusion.repeated_steps
    vision_keys = ("dino", "siglip")
    llm_keys = ("projector",) if v.freeze_llm else ("projector", "llm")
    merge = lambda sub, names: {"params": dict(p, vlm=dict(p["vlm"], **{k: sub[k] for k in names}))}
    pick = lambda names: {k: p["vlm"][k] for k in names}
    pv = image_to_pixel_values(batch["image"])
    keep = jnp.ones((b,), bool)
    features = model.apply(params, pv, method=lambda m, x: m.vlm.vision_features(x))
    fns = {}

    def vision_out(sub):
        return model.apply(merge(sub, vision_keys), pv, method=lambda m, x: m.vlm.vision_features(x))

    if v.freeze_vision:
        fns["vision"] = (jax.jit(vision_out), (pick(vision_keys),))
    else:
        cot = jnp.ones_like(features)
        fns["vision"] = (jax.jit(jax.grad(lambda s: jnp.sum(vision_out(s).astype(jnp.float32) * cot))),
                         (pick(vision_keys),))

    def llm_loss(sub, feats):
        out = model.apply(merge(sub, llm_keys), feats, batch["input_ids"], batch["attention_mask"], keep,
                          method=lambda m, *a: m.vlm.language(*a))
        return jnp.sum(jnp.square(out["cognition"].astype(jnp.float32)))

    grad_feats = () if v.freeze_vision else (1,)
    fns["llm"] = (jax.jit(jax.grad(llm_loss, argnums=(0,) + grad_feats)), (pick(llm_keys), features))
    if config.model.use_point_branch:
        def pen_loss(sub, geometry):   # the step's point map (an argument: a constant would fold away)
            inputs = transforms.model_inputs(geometry, config, xp=jnp)
            out = model.apply({"params": dict(p, pen=sub)}, inputs["points"], inputs["point_valid"],
                              method=lambda m, *a: m.point_encoder(*a))
            return jnp.sum(jnp.square(out.astype(jnp.float32)))
        geometry = {k: batch[k] for k in transforms.GEOMETRY_KEYS}
        fns["pen"] = (jax.jit(jax.grad(pen_loss)), (p["pen"], geometry))

    sched = diffusion.make_schedule(config.diffusion.num_train_steps, config.diffusion.schedule)
    m = config.model
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(-1, 1, (b * r, m.chunk, m.action_dim)), jnp.float32)
    eps = jnp.asarray(rng.normal(size=actions.shape), jnp.float32)
    t = jnp.asarray(rng.integers(0, sched.num_train_steps, (b * r,)), jnp.int32)
    x_t = diffusion.add_noise(sched, actions, eps, t)
    modes = jnp.asarray(rng.integers(0, 3, (b * r,)), jnp.int32)
    f_vl = jnp.zeros((b * r, v.llm.width), m.compute_dtype)
    f_geo = jnp.zeros((b * r, m.pen.width), m.compute_dtype)

    def dit_loss(sub, f_vl, f_geo):
        pred, _ = model.apply({"params": dict(p, action_expert=sub)}, x_t, t, f_vl, f_geo, modes,
                              jnp.zeros((b * r,), bool), method=GeoVLA.denoise)
        return diffusion.epsilon_loss(pred, eps)

    fns["dit"] = (jax.jit(jax.grad(dit_loss, argnums=(0, 1, 2))), (p["action_expert"], f_vl, f_geo))

    optimizer = make_optimizer(config, params)
    opt_state = optimizer.init(params)
    grads = jax.tree.map(lambda x, keep: x * 1e-3 if keep else jnp.zeros_like(x), params,
                         trainable_mask(params, config))

    def update(params, grads, opt_state):
        import optax
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    fns["optimizer"] = (jax.jit(update), (params, grads, opt_state))
    return fns


def main():
    import train_step

    ap = argparse.ArgumentParser()
    train_step.add_config_args(ap)
    ap.add_argument("--overrides", default="", help="a:b=c:... config overrides (full paths)")
    ap.add_argument("--iters", type=int, default=10)
    args = ap.parse_args()

    import time
    import jax
    from geovla_jax.training import flops
    from geovla_jax.data.synthetic import synthetic_batch

    budget = common.Budget(args.budget_s)
    print(common.environment(), flush=True)
    config = train_step.make_config(args, common.parse_overrides(args.overrides))
    spec = common.spec_peak_tflops()
    params = common.random_params(config)
    batch = jax.device_put(synthetic_batch(config, args.batch))
    fns = component_fns(config, params, batch)
    model_flops = flops.train_components_flops(config, args.batch)
    m = config.model
    print(f"variant={args.variant} llm_layers={m.vlm.llm.depth} batch={args.batch} "
          f"repeated_steps={config.diffusion.repeated_steps} freeze_vision={m.vlm.freeze_vision} "
          f"freeze_llm={m.vlm.freeze_llm} attention={m.attention} remat={m.vlm.remat}/{m.vlm.remat_policy}"
          f"/vision={m.vlm.remat_vision}", flush=True)
    total_s = 0.0
    for name, (fn, fn_args) in fns.items():
        if budget.spent():
            print(f"{name:10s} skipped (budget spent)", flush=True)
            continue
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*fn_args))
        compile_s = time.perf_counter() - t0
        sec = common.time_fn(fn, *fn_args, warmup=2, iters=args.iters)
        total_s += sec
        line = f"{name:10s} {sec * 1e3:9.2f} ms"
        if name in model_flops:
            tflops = model_flops[name] / sec / 1e12
            line += f"  {model_flops[name] / 1e12:8.3f} TFLOP  {tflops:7.1f} TFLOP/s"
            if spec:
                line += f"  MFU {tflops / spec:6.1%}"
        print(line + f"  (compile {compile_s:.1f}s)", flush=True)
    all_flops = sum(model_flops.values())
    line = f"{'sum':10s} {total_s * 1e3:9.2f} ms  {all_flops / 1e12:8.3f} TFLOP  {all_flops / total_s / 1e12:7.1f} TFLOP/s"
    if spec:
        line += f"  MFU {all_flops / total_s / 1e12 / spec:6.1%}"
    print(line + "   (compare bench/train_step.py with the same flags)")
    print(f"peak device memory {common.peak_memory_gib():.1f} GiB")


if __name__ == "__main__":
    main()

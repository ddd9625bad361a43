"""Our VLM prefill, and a train step of its LLM, against the PyTorch reference of the same network, same card.

  python bench/vlm_peer.py --variant=paper --batches=1,8 --budget_s=540          # on the GPU
  python bench/vlm_peer.py --variant=tiny --batches=1,2 --train_layers=2          # CPU smoke run

The reference is what a PyTorch user of OpenVLA runs: timm DINOv2-reg4 L/14 and SigLIP SO400M/14 (only
the blocks up to Prismatic's feature layer, as ours), the fused GELU projector, and HF transformers'
LlamaModel, random weights, bf16, SDPA attention, eager and under torch.compile. Both sides get the same
token count (BOS + 256 patches + the rest of a full-length prompt, no padding) and return the final
hidden states [B, S, D]. The train step is the LLM alone (--train_layers blocks, float32 master weights,
bf16 compute, AdamW with clipping, loss mean(h^2)), with remat/gradient checkpointing on both sides or
on neither (--train_remat).

Each side runs in its own subprocess, one after the other (they would fight over device memory and
CUDA libraries in one process); the parent prints every row as it comes and then the table of ratios.
"""

import argparse
import json
import os
import subprocess
import sys
import time

import common

ROW = "ROW "


def emit(**row):
    print(ROW + json.dumps(row), flush=True)


def shapes(config):
    """(tokens S, text length L, vision patches Nv) of the prefill; S = 1 + Nv + L - 1."""
    from geovla_jax.models.vit import num_patches
    v = config.model.vlm
    nv = num_patches(v.dino)
    return 1 + nv + v.max_text_len - 1, v.max_text_len, nv


def load_config(args):
    from geovla_jax.configs import libero
    config = libero.get_config(args.variant)
    config.model.vlm.checkpoint = "none"
    return config


# ------------------------------------------------------------------ JAX side

def jax_worker(args):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    from geovla_jax.serving import inference_form
    from geovla_jax.models.llama import Llama
    from geovla_jax.models.prismatic import PrismaticVLM

    budget = common.Budget(args.budget_s)
    print(common.environment(), flush=True)
    config = load_config(args)
    s, length, _ = shapes(config)
    dtype = jnp.dtype(config.model.compute_dtype)
    form = inference_form.inference_config(config)
    size = config.model.vlm.image_size
    abstract = jax.eval_shape(PrismaticVLM(config.model.vlm, dtype).init, jax.random.PRNGKey(0),
                              jnp.zeros((1, size, size, 6)), jnp.zeros((1, length), jnp.int32),
                              jnp.ones((1, length), bool))
    params = inference_form.inference_params(config, {"params": {"vlm": common.random_tree(abstract)["params"]}})
    params = {"params": params["params"]["vlm"]}
    model = PrismaticVLM(form.model.vlm, dtype, form.model.attention, form.model.fused)
    prefill = jax.jit(lambda p, pv, ids, mask: model.apply(p, pv, ids, mask, right_padded=True)["hidden"])
    print(f"jax: attention={form.model.attention} scan_layers={form.model.vlm.scan_layers} fused={form.model.fused} "
          f"weights={common.dtype_summary(params)} tokens={s}", flush=True)
    for b in args.batch_list:
        if budget.spent():
            break
        pv = jnp.asarray(np.random.default_rng(0).normal(size=(b, size, size, 6)), jnp.float32)
        ids = jnp.ones((b, length), jnp.int32)
        mask = jnp.ones((b, length), bool)
        t0 = time.perf_counter()
        jax.block_until_ready(prefill(params, pv, ids, mask))
        compile_s = time.perf_counter() - t0
        emit(impl="jax", what="prefill", batch=b, tokens=s, compile_s=round(compile_s, 1),
             ms=1e3 * common.time_fn(prefill, params, pv, ids, mask, warmup=3, iters=args.iters))
    del params
    if not args.train_layers or budget.spent():
        return
    llm_cfg = config.model.vlm.llm.copy_and_resolve_references()
    llm_cfg.depth = args.train_layers
    remat = args.train_remat != "none"
    llm = Llama(llm_cfg, dtype, scan=True, remat=remat, remat_policy=args.train_remat if remat else "nothing_saveable",
                attention=config.model.attention)
    b = args.train_batch
    embeds = jnp.asarray(np.random.default_rng(1).normal(size=(b, s, llm_cfg.width)) * 0.02, dtype)
    key_mask = jnp.ones((b, s), bool)
    abstract = jax.eval_shape(llm.init, jax.random.PRNGKey(0), embeds, key_mask)
    p = common.random_tree(abstract)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(2e-5))
    state = (p, opt.init(p))

    @jax.jit
    def step(state, embeds):
        p, o = state
        loss_fn = lambda p: jnp.mean(jnp.square(llm.apply(p, embeds, key_mask, True).astype(jnp.float32)))
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, o = opt.update(grads, o, p)
        return (optax.apply_updates(p, updates), o), loss

    t0 = time.perf_counter()
    state, loss = step(state, embeds)
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t0
    run = lambda: jax.block_until_ready(step(state, embeds))   # the same state each call: timing only
    emit(impl="jax", what=f"llm_train_step_{args.train_layers}layers_remat={args.train_remat}", batch=b, tokens=s,
         compile_s=round(compile_s, 1), ms=1e3 * common.time_host(run, warmup=2, iters=args.iters))


# ------------------------------------------------------------------ PyTorch side

def torch_reference(config, device, dtype):
    """(forward(dino_px, siglip_px, ids) -> hidden [B, S, D], llm) built with timm + transformers."""
    import timm
    import torch
    import transformers
    from geovla_jax.configs.libero import DINOV2_ID, SIGLIP_ID
    from geovla_jax.models.vit import feature_depth

    v = config.model.vlm

    def vit(name, c):
        return timm.create_model(name.split(".")[0], pretrained=False, num_classes=0, img_size=c.image_size,
                                 patch_size=c.patch_size, embed_dim=c.width, depth=feature_depth(c),
                                 num_heads=c.heads, mlp_ratio=c.mlp_dim / c.width).eval()

    torch.set_default_dtype(dtype)
    with torch.device(device):
        dino, siglip = vit(DINOV2_ID, v.dino), vit(SIGLIP_ID, v.siglip)
        cv, d = v.dino.width + v.siglip.width, v.llm.width
        projector = torch.nn.Sequential(torch.nn.Linear(cv, v.projector_hidden), torch.nn.GELU(),
                                        torch.nn.Linear(v.projector_hidden, d), torch.nn.GELU(), torch.nn.Linear(d, d))
        llm = transformers.LlamaModel(llama_config(v.llm, v.llm.depth)).eval()
    torch.set_default_dtype(torch.float32)

    def forward(dino_px, siglip_px, ids):
        feats = torch.cat([dino.forward_features(dino_px)[:, dino.num_prefix_tokens:],
                           siglip.forward_features(siglip_px)[:, siglip.num_prefix_tokens:]], -1)
        emb = llm.embed_tokens(ids)
        embeds = torch.cat([emb[:, :1], projector(feats), emb[:, 1:]], 1)
        return llm(inputs_embeds=embeds, use_cache=False).last_hidden_state

    return forward


def llama_config(c, depth):
    import transformers
    cfg = transformers.LlamaConfig(vocab_size=c.vocab_size, hidden_size=c.width, intermediate_size=c.mlp_dim,
                                   num_hidden_layers=depth, num_attention_heads=c.heads,
                                   num_key_value_heads=c.kv_heads, rms_norm_eps=c.norm_eps, rope_theta=c.rope_theta)
    cfg._attn_implementation = "sdpa"
    return cfg


def torch_time(fn, sync, warmup, iters):
    import statistics
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def torch_worker(args):
    import torch
    import transformers

    budget = common.Budget(args.budget_s)
    cuda = torch.cuda.is_available()
    device = "cuda" if cuda else "cpu"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    print(f"torch={torch.__version__} transformers={transformers.__version__} device="
          f"{torch.cuda.get_device_name() if cuda else 'cpu'} mode={args.worker}", flush=True)
    config = load_config(args)
    s, length, _ = shapes(config)
    mode = args.worker.partition(":")[2] or "default"
    compiled = args.worker.startswith("torch_compile")
    impl = f"torch.compile({mode})" if compiled else "torch eager"
    forward = torch_reference(config, device, torch.bfloat16)
    if compiled:
        forward = torch.compile(forward, mode=mode)
    size = config.model.vlm.image_size
    for b in args.batch_list:
        if budget.spent():
            break
        px = torch.randn(b, 3, size, size, device=device, dtype=torch.bfloat16)
        ids = torch.ones(b, length, dtype=torch.long, device=device)
        with torch.inference_mode():
            t0 = time.perf_counter()
            forward(px, px, ids)
            sync()
            compile_s = time.perf_counter() - t0
            ms = 1e3 * torch_time(lambda f=forward: f(px, px, ids), sync, 3, args.iters)
        emit(impl=impl, what="prefill", batch=b, tokens=s, compile_s=round(compile_s, 1), ms=ms)
    if not args.train_layers or budget.spent():
        return
    del forward
    with torch.device(device):
        llm = transformers.LlamaModel(llama_config(config.model.vlm.llm, args.train_layers))   # float32 master weights
    if args.train_remat != "none":   # the newer name first (transformers >= 5 warns on the old one)
        (getattr(llm, "activation_checkpointing_enable", None) or llm.gradient_checkpointing_enable)()
    llm.train()
    opt = torch.optim.AdamW(llm.parameters(), lr=2e-5, fused=cuda)
    b = args.train_batch
    embeds = torch.randn(b, s, config.model.vlm.llm.width, device=device) * 0.02
    body = torch.compile(llm) if compiled else llm

    def step():
        with torch.autocast(device, dtype=torch.bfloat16):
            loss = body(inputs_embeds=embeds, use_cache=False).last_hidden_state.float().square().mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(llm.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)

    t0 = time.perf_counter()
    step()
    sync()
    compile_s = time.perf_counter() - t0
    emit(impl=impl, what=f"llm_train_step_{args.train_layers}layers_remat={args.train_remat}", batch=b, tokens=s,
         compile_s=round(compile_s, 1), ms=1e3 * torch_time(step, sync, 2, args.iters))


# ------------------------------------------------------------------ parent

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="paper")
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--impls", default="jax,torch,torch_compile",
                    help="jax | torch (eager) | torch_compile[:mode], e.g. torch_compile:reduce-overhead")
    ap.add_argument("--train_layers", type=int, default=4, help="LLM blocks in the train-step row (0 = none)")
    ap.add_argument("--train_batch", type=int, default=8)
    ap.add_argument("--train_remat", default="nothing_saveable",
                    help="'none' or a remat policy (layer_stack.REMAT_POLICIES); torch checkpoints iff not none")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--budget_s", type=float, default=1e9)
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.batch_list = [int(x) for x in args.batches.split(",")]
    if args.worker:
        return (jax_worker if args.worker == "jax" else torch_worker)(args)

    budget = common.Budget(args.budget_s)
    rows = []
    for impl in args.impls.split(","):
        if budget.left() < 20:
            print(f"{impl}: skipped (budget spent)", flush=True)
            continue
        argv = [a for a in sys.argv[1:] if not a.startswith(("--budget_s", "--worker", "--impls"))]
        cmd = [sys.executable, os.path.abspath(__file__), f"--worker={impl}", f"--budget_s={budget.left() - 15:.0f}"]
        proc = subprocess.Popen(cmd + argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            for line in proc.stdout:
                if line.startswith(ROW):
                    rows.append(json.loads(line[len(ROW):]))
                    r = rows[-1]
                    print(f"{r['impl']:>30s} {r['what']:>40s} batch={r['batch']:3d} {r['ms']:9.2f} ms "
                          f"(first call {r['compile_s']}s)", flush=True)
                elif "Failed to import" not in line:
                    print(f"  [{impl}] {line.rstrip()}", flush=True)
            proc.wait(timeout=max(budget.left(), 1))
        except subprocess.TimeoutExpired:
            proc.kill()
            print(f"{impl}: killed at the budget", flush=True)
        if proc.returncode:
            print(f"{impl}: exit {proc.returncode}", flush=True)
    ours = {(r["what"], r["batch"]): r["ms"] for r in rows if r["impl"] == "jax"}
    print("\nours vs the PyTorch reference (their ms / our ms; > 1 = we are faster)")
    for r in rows:
        if r["impl"] != "jax" and (r["what"], r["batch"]) in ours:
            mine = ours[(r["what"], r["batch"])]
            print(f"  {r['what']:>40s} batch={r['batch']:3d} tokens={r['tokens']}: jax {mine:8.2f} ms, "
                  f"{r['impl']} {r['ms']:8.2f} ms -> {r['ms'] / mine:5.2f}x")


if __name__ == "__main__":
    main()

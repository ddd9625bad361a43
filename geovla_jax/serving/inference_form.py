"""The policy's form of a GeoVLA: the same function as the trained model, laid out for latency.

`inference_config(config)` is a copy of the config whose model has no remat, VLM layers unrolled (or
scanned, config.model.inference.scan_layers) and, with `fuse_projections`, fused projections
(config.model.fused). `inference_params(config, params)` maps the trained params (float32, layer-stacked)
onto that model once: weight matrices cast to the inference dtype, stacks unstacked, and the kernels of
q|k|v (k|v for cross-attention), Llama's gate|up and the experts' FFNs concatenated.

What stays float32: biases and scales (norms, LayerScale: LayerNorm and RMSNorm apply their scale in
float32, the rest are cast where used, and together they weigh nothing), the 3DAE's ε head (a float32
matmul: DDIM divides ε's error by sqrt(ᾱ_t), by up to 25 at t = 90) and the dynamic router (float32
softmax). Every other weight is consumed in the compute dtype, so storing it there changes nothing but
the bytes read per call.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from geovla_jax.models.dit import expert_names
from geovla_jax.models.layer_stack import unstack_layers

FLOAT32_MODULES = ("head", "router")   # under action_expert: the ε head; the dynamic router
FLOAT32_LEAVES = ("bias", "scale")     # biases, norm and LayerScale scales


def inference_dtype(config):
    return jnp.dtype(config.model.inference.param_dtype or config.model.compute_dtype)


def inference_config(config):
    """A copy of `config` whose model is the inference form (no remat, unrolled layers, fused projections)."""
    c = config.copy_and_resolve_references()
    with c.unlocked():
        # a stack can be unrolled from trained scanned params, not the reverse
        c.model.vlm.scan_layers = c.model.inference.scan_layers and c.model.vlm.scan_layers
        c.model.vlm.remat = False
        c.model.fused = bool(c.model.inference.fuse_projections)
    return c


def _cast(path, x, dtype):
    names = [str(getattr(k, "key", k)) for k in path]
    keep = names[-1] in FLOAT32_LEAVES or not jnp.issubdtype(x.dtype, jnp.floating) or (
        "action_expert" in names and any(n in FLOAT32_MODULES for n in names))
    return jnp.asarray(x) if keep else jnp.asarray(x, dtype)


def fuse_projections(tree):
    """Concatenate the projections of every Llama block, attention block and MoE FFN (any nesting)."""
    if not isinstance(tree, Mapping):
        return tree
    out = {k: fuse_projections(v) for k, v in tree.items()}
    if {"q_proj", "k_proj", "v_proj"} <= set(out):                 # llama.LlamaBlock
        cat = lambda *names: {"kernel": jnp.concatenate([out.pop(n)["kernel"] for n in names], axis=-1)}
        out["qkv_proj"] = cat("q_proj", "k_proj", "v_proj")
        out["gate_up_proj"] = cat("gate_proj", "up_proj")
    attn = out.get("attn")
    if isinstance(attn, Mapping) and {"query", "key", "value"} <= set(attn):   # attention.Block
        fused = ("key", "value") if "norm_context" in out else ("query", "key", "value")
        stack = lambda leaf: jnp.stack([attn[n][leaf] for n in fused], axis=-3)   # [.., W, n, H, D] / [.., n, H, D]
        joined = {"kernel": stack("kernel"), "bias": stack("bias")}
        out["attn"] = {k: v for k, v in attn.items() if k not in fused}
        out["attn"]["kv" if len(fused) == 2 else "qkv"] = joined
    experts = [k for k in out if k.startswith("expert_")]
    if experts:                                                    # dit.MoeFfn
        e = [out.pop(f"expert_{n}") for n in expert_names(len(experts))]
        out["experts_fc1"] = {"kernel": jnp.concatenate([x["fc1"]["kernel"] for x in e], axis=-1),
                              "bias": jnp.concatenate([x["fc1"]["bias"] for x in e], axis=-1)}
        out["experts_fc2"] = {"kernel": jnp.concatenate([x["fc2"]["kernel"] for x in e], axis=-2)}
        out["experts_fc2_bias"] = jnp.stack([x["fc2"]["bias"] for x in e], axis=-2)
    return out


def inference_params(config, params):
    """Trained params ({'params': ...}, float32, as the training config lays them out) -> the params of
    `inference_config(config)`'s model, on the default device. Call once (it copies every weight)."""
    c = inference_config(config)
    dtype = inference_dtype(config)
    tree = jax.tree_util.tree_map_with_path(lambda p, x: _cast(p, x, dtype), params)
    if config.model.vlm.scan_layers and not c.model.vlm.scan_layers:
        tree = unstack_layers(tree)
    return fuse_projections(tree) if c.model.fused else tree

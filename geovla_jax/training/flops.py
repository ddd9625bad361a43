"""Analytic model FLOPs of a GeoVLA train step and of one `act` call (for MFU, as MaxText counts).

A multiply-add is 2 FLOPs; attention counts QKᵀ and AV over all (query, key) pairs (4·Tq·Tk·d),
causal masking ignored. Remat recomputation is *not* counted (model FLOPs, not hardware FLOPs).
Training multiplies a component's forward FLOPs by 3 (forward + two backward matmuls) when it is
trained, by 2 when it is frozen but gradients must flow through it to a trained part below, and by 1
when nothing below it trains (frozen vision backbones are forward-only).
"""

from __future__ import annotations


def dense(tokens, d_in, d_out):
    return 2 * tokens * d_in * d_out


def attention_core(t_q, t_k, width):
    return 4 * t_q * t_k * width


def vit_forward(cfg) -> float:
    from geovla_jax.models.vit import feature_depth, num_patches
    n = num_patches(cfg)
    t = n + int(cfg.class_token) + cfg.num_registers
    d = cfg.width
    per_block = 4 * dense(t, d, d) + 2 * dense(t, d, cfg.mlp_dim) + attention_core(t, t, d)
    return dense(n, cfg.patch_size ** 2 * 3, d) + feature_depth(cfg) * per_block


def projector_forward(vlm, n_vis) -> float:
    c_in = vlm.dino.width + vlm.siglip.width
    d = vlm.llm.width
    return dense(n_vis, c_in, vlm.projector_hidden) + dense(n_vis, vlm.projector_hidden, d) + dense(n_vis, d, d)


def llm_forward(llm, tokens) -> float:
    d, kv = llm.width, llm.width * llm.kv_heads // llm.heads
    per_layer = (2 * dense(tokens, d, d) + 2 * dense(tokens, d, kv) + 3 * dense(tokens, d, llm.mlp_dim)
                 + attention_core(tokens, tokens, d))
    return llm.depth * per_layer


def block_forward(t_q, t_k, width, mlp_ratio, self_attention=True, ffn_copies=1):
    kv_tokens = t_q if self_attention else t_k
    attn = 2 * dense(t_q, width, width) + 2 * dense(kv_tokens, width, width) + attention_core(t_q, t_k, width)
    return attn + ffn_copies * 2 * dense(t_q, width, width * mlp_ratio)


def pen_forward(pen) -> float:
    if pen.encoder != "pen":
        stride = pen.baseline_stride
        n = (pen.map_size // stride) ** 2
        chans = (3,) + tuple(pen.dp3_channels if pen.encoder == "mlp" else pen.pointnet_channels)
        f = sum(dense(n, a, b) for a, b in zip(chans[:-1], chans[1:]))
        return f + (dense(1, chans[-1], pen.width) if pen.encoder == "mlp"
                    else dense(1, chans[-1], pen.pointnet_head) + dense(1, pen.pointnet_head, pen.width))
    f, size, c_in = 0, pen.map_size, 4
    for c_out in pen.conv_channels:
        size //= 2
        f += 2 * size * size * pen.conv_kernel ** 2 * c_in * c_out
        c_in = c_out
    n = pen.grid ** 2
    f += dense(n, c_in, pen.width)
    f += pen.cross_layers * block_forward(1, n, pen.width, pen.mlp_ratio, self_attention=False)
    f += pen.self_layers * block_forward(n + 1, n + 1, pen.width, pen.mlp_ratio)
    return f


def dit_forward(model) -> float:
    """One action-expert call for one sample (both experts counted under static/dynamic routing)."""
    d = model.dit
    w = d.width
    n_cond = 3 if model.state_dim else 2
    t = n_cond + model.chunk
    copies = 1 if d.routing == "none" else d.num_experts
    f = dense(1, model.vlm.llm.width, w) + dense(1, model.pen.width, w) + dense(model.chunk, model.action_dim, w)
    f += dense(1, d.time_embed_dim, w) + dense(1, w, w) + dense(model.chunk, w, model.action_dim)
    return f + d.depth * block_forward(t, t, w, d.mlp_ratio, ffn_copies=copies)


def forward_components(config) -> dict:
    """Per-sample forward FLOPs of each component (the DiT once)."""
    from geovla_jax.models.vit import num_patches
    m = config.model
    v = m.vlm
    n_vis = num_patches(v.dino)
    tokens = 1 + n_vis + v.max_text_len - 1
    out = {"vision": vit_forward(v.dino) + vit_forward(v.siglip), "projector": projector_forward(v, n_vis),
           "llm": llm_forward(v.llm, tokens), "dit": dit_forward(m)}
    out["pen"] = pen_forward(m.pen) if m.use_point_branch else 0.0
    return out


def train_components_flops(config, global_batch: int | None = None) -> dict:
    """Model FLOPs of one training step per component over the global batch: vision (the two ViTs), llm
    (projector + LLM), pen, dit (all repeated draws). Multipliers as in the module docstring."""
    b = config.train.global_batch if global_batch is None else global_batch
    f = forward_components(config)
    v = config.model.vlm
    vision_mult = 1 if v.freeze_vision else 3
    llm_mult = 2 if v.freeze_llm else 3  # the projector below it always trains
    return {"vision": b * vision_mult * f["vision"], "llm": b * (3 * f["projector"] + llm_mult * f["llm"]),
            "pen": b * 3 * f["pen"], "dit": b * 3 * config.diffusion.repeated_steps * f["dit"]}


def train_step_flops(config, global_batch: int | None = None) -> float:
    """Model FLOPs of one training step over the global batch."""
    return sum(train_components_flops(config, global_batch).values())


def act_flops(config, batch: int, num_steps: int | None = None, guided: bool = True) -> float:
    """Model FLOPs of one `act`: VLM + PEN once, the DiT per DDIM step (twice under guidance)."""
    f = forward_components(config)
    steps = config.diffusion.num_inference_steps if num_steps is None else num_steps
    dit_calls = steps * (2 if guided else 1)
    return batch * (f["vision"] + f["projector"] + f["llm"] + f["pen"] + dit_calls * f["dit"])

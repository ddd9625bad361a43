"""Attention kernels and the pre-LayerNorm transformer blocks shared by the PEN and the action expert.

`dot_product_attention` is the one entry point every model uses (ViTs, Llama, PEN, 3DAE): it picks
XLA's attention or cuDNN's fused flash attention (config.model.attention = xla | cudnn | auto), so
the whole model switches kernels with one field. Masks are boolean (True = may attend); a masked
logit gets a large *finite* negative value in both kernels, so a fully-masked row gives finite output
instead of NaN (an all-invalid point map must never poison a batch) and masked keys get zero weight.
"""

from __future__ import annotations

from typing import Callable, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from geovla_jax.models.rope import apply_rotary

MASK_VALUE = -1e30
IMPLEMENTATIONS = ("xla", "cudnn", "auto")


def attention_weights(q, k, mask=None):
    """Softmax weights [B, H, Nq, Nk] from q [B,Nq,H,D], k [B,Nk,H,D], computed in float32."""
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    if mask is not None:
        logits = jnp.where(mask[:, None], logits, MASK_VALUE)
    return jax.nn.softmax(logits, axis=-1)


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda")


def cudnn_supports(q, k, masked: bool) -> bool:
    """Whether cuDNN's flash attention takes these shapes: bf16/fp16, head dim a multiple of 8 and at most
    128, and (with a mask, which becomes a bias whose backward needs it) even query and key lengths."""
    head_dim, t, s = q.shape[-1], q.shape[1], k.shape[1]
    if q.dtype not in (jnp.bfloat16, jnp.float16) or head_dim % 8 or head_dim > 128:
        return False
    return not masked or (t % 2 == 0 and s % 2 == 0)


def resolve_implementation(implementation: str, q, k, masked: bool) -> str:
    """'auto' -> 'cudnn' on a GPU where `cudnn_supports`, else 'xla'. Others are returned as given."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"model.attention must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    if implementation == "auto":
        return "cudnn" if on_gpu() and cudnn_supports(q, k, masked) else "xla"
    return implementation


def dot_product_attention(q, k, v, *, mask=None, is_causal=False, kv_lengths=None, implementation="xla"):
    """q [B, T, N, D], k/v [B, S, K, D] (K divides N) -> [B, T, N, D], softmax in float32.

    mask: bool broadcastable to [B, N, T, S]; is_causal: key j <= query i; kv_lengths: int32 [B], keys at
    or past the length are masked (the cheap form of a right-padding mask: cuDNN masks it natively).
    """
    impl = resolve_implementation(implementation, q, k, mask is not None)
    if impl == "cudnn" and mask is not None:   # cuDNN takes the mask as a full [B|1, N|1, T, S] bias
        mask = jnp.broadcast_to(mask, mask.shape[:2] + (q.shape[1], k.shape[1]))
    if kv_lengths is not None:
        kv_lengths = kv_lengths.astype(jnp.int32)
    return jax.nn.dot_product_attention(q, k, v, mask=mask, is_causal=is_causal,
                                        key_value_seq_lengths=kv_lengths, implementation=impl)


class Attention(nn.Module):
    """Multi-head attention; queries from `x`, keys/values from `context` (self-attention if None).

    fused: the inference form (serving/inference_form.py), whose q|k|v (self-attention) or k|v
    (cross-attention) kernels are concatenated into one `qkv` / `kv` matmul.
    """

    num_heads: int
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"
    fused: bool = False

    @nn.compact
    def __call__(self, x, context=None, mask=None, q_angles=None, k_angles=None):
        width = x.shape[-1]
        head_dim = width // self.num_heads
        dense = lambda shape, name: nn.DenseGeneral(shape + (self.num_heads, head_dim), dtype=self.dtype, name=name)
        if not self.fused:
            context = x if context is None else context
            q, k, v = dense((), "query")(x), dense((), "key")(context), dense((), "value")(context)
        elif context is None:
            qkv = dense((3,), "qkv")(x)                       # [B, N, 3, H, D]
            q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        else:
            kv = dense((2,), "kv")(context)
            q, k, v = dense((), "query")(x), kv[:, :, 0], kv[:, :, 1]
        if q_angles is not None:
            q = apply_rotary(q, q_angles)
        if k_angles is not None:
            k = apply_rotary(k, k_angles)
        out = dot_product_attention(q, k, v, mask=None if mask is None else mask[:, None],
                                    implementation=self.attention)
        return nn.DenseGeneral(width, axis=(-2, -1), dtype=self.dtype, name="out")(out)


class Mlp(nn.Module):
    """Two-layer GELU MLP (the FFN of a transformer block, and each MoE expert)."""

    hidden: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        h = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x), approximate=True)
        return nn.Dense(x.shape[-1], dtype=self.dtype, name="fc2")(h)


class Block(nn.Module):
    """Pre-LN block: x + Attn(LN(x), LN(context)), then x + FFN(LN(x)).

    `ffn` lets the action expert swap in a mixture-of-experts feed-forward: a module factory (e.g. a
    functools.partial) called with name="ffn"; its module maps (h, *ffn_args) -> (out, aux) where aux
    is a scalar auxiliary loss. `attention` / `fused`: see `Attention`.
    """

    num_heads: int
    mlp_ratio: int = 4
    dtype: jnp.dtype = jnp.float32
    ffn: Optional[Callable[..., nn.Module]] = None
    attention: str = "xla"
    fused: bool = False

    @nn.compact
    def __call__(self, x, context=None, mask=None, q_angles=None, k_angles=None, ffn_args=()):
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        ctx = None if context is None else nn.LayerNorm(dtype=self.dtype, name="norm_context")(context)
        attn = Attention(self.num_heads, self.dtype, self.attention, self.fused, name="attn")
        x = x + attn(h, ctx, mask, q_angles, k_angles)
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        if self.ffn is None:
            return x + Mlp(x.shape[-1] * self.mlp_ratio, self.dtype, name="mlp")(h), jnp.zeros((), jnp.float32)
        out, aux = self.ffn(name="ffn")(h, *ffn_args)
        return x + out, aux

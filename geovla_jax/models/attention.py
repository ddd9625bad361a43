"""Attention and pre-LayerNorm transformer blocks shared by the PEN and the action expert.

Masks are boolean [B, Nq, Nk] (True = may attend). Masked logits get a large *finite* negative
value, so a fully-masked row gives finite output instead of NaN (an all-invalid point map must
never poison a batch) and masked keys contribute exactly zero weight.
"""

from __future__ import annotations

from typing import Callable, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from geovla_jax.models.rope import apply_rotary

MASK_VALUE = -1e30


def attention_weights(q, k, mask=None):
    """Softmax weights [B, H, Nq, Nk] from q [B,Nq,H,D], k [B,Nk,H,D], computed in float32."""
    scale = q.shape[-1] ** -0.5
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    if mask is not None:
        logits = jnp.where(mask[:, None], logits, MASK_VALUE)
    return jax.nn.softmax(logits, axis=-1)


class Attention(nn.Module):
    """Multi-head attention; queries from `x`, keys/values from `context` (self-attention if None)."""

    num_heads: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, context=None, mask=None, q_angles=None, k_angles=None):
        context = x if context is None else context
        width = x.shape[-1]
        head_dim = width // self.num_heads
        dense = lambda name: nn.DenseGeneral((self.num_heads, head_dim), dtype=self.dtype, name=name)
        q, k, v = dense("query")(x), dense("key")(context), dense("value")(context)
        if q_angles is not None:
            q = apply_rotary(q, q_angles)
        if k_angles is not None:
            k = apply_rotary(k, k_angles)
        weights = attention_weights(q, k, mask).astype(self.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v)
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
    is a scalar auxiliary loss.
    """

    num_heads: int
    mlp_ratio: int = 4
    dtype: jnp.dtype = jnp.float32
    ffn: Optional[Callable[..., nn.Module]] = None

    @nn.compact
    def __call__(self, x, context=None, mask=None, q_angles=None, k_angles=None, ffn_args=()):
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        ctx = None if context is None else nn.LayerNorm(dtype=self.dtype, name="norm_context")(context)
        x = x + Attention(self.num_heads, self.dtype, name="attn")(h, ctx, mask, q_angles, k_angles)
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        if self.ffn is None:
            return x + Mlp(x.shape[-1] * self.mlp_ratio, self.dtype, name="mlp")(h), jnp.zeros((), jnp.float32)
        out, aux = self.ffn(name="ffn")(h, *ffn_args)
        return x + out, aux

"""Llama-2 decoder (RMSNorm, rotary embeddings, SwiGLU, optional grouped KV heads) over given embeddings.

Prismatic feeds the decoder embeddings, not ids (vision tokens are spliced in after BOS), so
`Llama.__call__` takes `embeds [B, S, D]` and a key mask; `Llama.embed` maps ids to embeddings.
Numerics follow HF `LlamaModel`: RMSNorm and rotary tables in float32, rotate-half RoPE on positions
0..S-1 (Prismatic right-pads, so positions are not shifted by padding), causal + padding mask on keys.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn
import ml_collections

from geovla_jax import parallel
from geovla_jax.models.layer_stack import BlockStack
from geovla_jax.models.rope import apply_rotary, rope_1d_angles


class RMSNorm(nn.Module):
    """x / rms(x) * scale, computed in float32 and cast back (HF LlamaRMSNorm). x [..., D]."""
    eps: float
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (scale * x32).astype(self.dtype)


class LlamaBlock(nn.Module):
    """x + attn(norm x); x + swiglu(norm x). x [B, S, D]; mask [B, 1, S, S] bool (True = may attend)."""
    width: int
    heads: int
    kv_heads: int
    mlp_dim: int
    eps: float
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x, mask, angles):
        x = parallel.constrain_activations(x)  # keep activations batch-sharded under FSDP
        b, s, d = x.shape
        hd = d // self.heads
        dense = lambda f, name: nn.Dense(f, use_bias=False, dtype=self.dtype, name=name)

        h = RMSNorm(self.eps, self.dtype, name="input_layernorm")(x)
        q = dense(self.heads * hd, "q_proj")(h).reshape(b, s, self.heads, hd)
        k = dense(self.kv_heads * hd, "k_proj")(h).reshape(b, s, self.kv_heads, hd)
        v = dense(self.kv_heads * hd, "v_proj")(h).reshape(b, s, self.kv_heads, hd)
        q, k = apply_rotary(q, angles), apply_rotary(k, angles)
        o = jax.nn.dot_product_attention(q, k, v, mask=mask)
        x = x + dense(d, "o_proj")(o.reshape(b, s, self.heads * hd))

        h = RMSNorm(self.eps, self.dtype, name="post_attention_layernorm")(x)
        h = nn.silu(dense(self.mlp_dim, "gate_proj")(h)) * dense(self.mlp_dim, "up_proj")(h)
        return x + dense(d, "down_proj")(h), None


class Llama(nn.Module):
    """Decoder-only LM. cfg: `config.model.vlm.llm` (vocab_size, width, depth, heads, kv_heads, mlp_dim,
    norm_eps, rope_theta, pad_id)."""
    cfg: ml_collections.ConfigDict
    dtype: jnp.dtype = jnp.float32
    scan: bool = True
    remat: bool = True

    def setup(self):
        c = self.cfg
        if c.width % c.heads or c.heads % c.kv_heads:
            raise ValueError(f"llm config: width {c.width}, heads {c.heads}, kv_heads {c.kv_heads} must divide")
        self.embed_tokens = nn.Embed(c.vocab_size, c.width, dtype=self.dtype,
                                     embedding_init=nn.initializers.normal(0.02))
        kw = dict(width=c.width, heads=c.heads, kv_heads=c.kv_heads, mlp_dim=c.mlp_dim, eps=c.norm_eps,
                  dtype=self.dtype)
        self.layers = BlockStack(LlamaBlock, c.depth, kw, self.scan, self.remat)
        self.norm = RMSNorm(c.norm_eps, self.dtype)
        self.lm_head = nn.Dense(c.vocab_size, use_bias=False, dtype=self.dtype)

    def embed(self, ids):
        """ids [B, L] int -> [B, L, D]."""
        return self.embed_tokens(ids)

    def logits(self, hidden):
        """hidden [B, S, D] (after the final norm) -> [B, S, vocab] in float32."""
        return self.lm_head(hidden).astype(jnp.float32)

    def __call__(self, embeds, key_mask):
        """embeds [B, S, D]; key_mask [B, S] bool (False = padding / dropped, never attended to).
        Returns the final hidden states [B, S, D] after the last RMSNorm."""
        s = embeds.shape[1]
        causal = jnp.tril(jnp.ones((s, s), bool))
        mask = causal[None, None] & key_mask[:, None, None, :]
        angles = rope_1d_angles(jnp.arange(s), self.cfg.width // self.cfg.heads, self.cfg.rope_theta)
        h = self.norm(self.layers(embeds.astype(self.dtype), mask, angles))
        if self.is_initializing():
            self.logits(h)   # create lm_head (part of the checkpoint and of the 7.54 B count)
        return h

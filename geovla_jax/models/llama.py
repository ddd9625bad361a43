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

from geovla_jax.shared import parallel
from geovla_jax.models.attention import dot_product_attention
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
    """x + attn(norm x); x + swiglu(norm x). x [B, S, D]; causal attention over keys allowed by `key_mask`
    [B, 1, 1, S] bool (True = may attend), or by `kv_lengths` [B] int (keys < length, right padding).

    fused: the inference form (serving/inference_form.py): q|k|v and gate|up are one matmul each.
    """
    width: int
    heads: int
    kv_heads: int
    mlp_dim: int
    eps: float
    dtype: jnp.dtype
    attention: str = "xla"
    fused: bool = False

    @nn.compact
    def __call__(self, x, key_mask, kv_lengths, angles):
        x = parallel.constrain_activations(x)  # keep activations batch-sharded under FSDP
        b, s, d = x.shape
        hd = d // self.heads
        dense = lambda f, name: nn.Dense(f, use_bias=False, dtype=self.dtype, name=name)

        h = RMSNorm(self.eps, self.dtype, name="input_layernorm")(x)
        nq, nkv = self.heads * hd, self.kv_heads * hd
        if self.fused:
            q, k, v = jnp.split(dense(nq + 2 * nkv, "qkv_proj")(h), (nq, nq + nkv), axis=-1)
        else:
            q, k, v = dense(nq, "q_proj")(h), dense(nkv, "k_proj")(h), dense(nkv, "v_proj")(h)
        q, k = q.reshape(b, s, self.heads, hd), k.reshape(b, s, self.kv_heads, hd)
        q, k = apply_rotary(q, angles), apply_rotary(k, angles)
        o = dot_product_attention(q, k, v.reshape(b, s, self.kv_heads, hd), mask=key_mask, is_causal=True,
                                  kv_lengths=kv_lengths, implementation=self.attention)
        x = x + dense(d, "o_proj")(o.reshape(b, s, self.heads * hd))

        h = RMSNorm(self.eps, self.dtype, name="post_attention_layernorm")(x)
        if self.fused:
            gate, up = jnp.split(dense(2 * self.mlp_dim, "gate_up_proj")(h), 2, axis=-1)
        else:
            gate, up = dense(self.mlp_dim, "gate_proj")(h), dense(self.mlp_dim, "up_proj")(h)
        return x + dense(d, "down_proj")(nn.silu(gate) * up), None


class Llama(nn.Module):
    """Decoder-only LM. cfg: `config.model.vlm.llm` (vocab_size, width, depth, heads, kv_heads, mlp_dim,
    norm_eps, rope_theta, pad_id). scan / remat / remat_policy: layer_stack.BlockStack; attention: the
    kernel (attention.dot_product_attention); fused: see LlamaBlock."""
    cfg: ml_collections.ConfigDict
    dtype: jnp.dtype = jnp.float32
    scan: bool = True
    remat: bool = True
    remat_policy: str = "nothing_saveable"
    attention: str = "xla"
    fused: bool = False

    def setup(self):
        c = self.cfg
        if c.width % c.heads or c.heads % c.kv_heads:
            raise ValueError(f"llm config: width {c.width}, heads {c.heads}, kv_heads {c.kv_heads} must divide")
        self.embed_tokens = nn.Embed(c.vocab_size, c.width, dtype=self.dtype,
                                     embedding_init=nn.initializers.normal(0.02))
        kw = dict(width=c.width, heads=c.heads, kv_heads=c.kv_heads, mlp_dim=c.mlp_dim, eps=c.norm_eps,
                  dtype=self.dtype, attention=self.attention, fused=self.fused)
        self.layers = BlockStack(LlamaBlock, c.depth, kw, self.scan, self.remat, self.remat_policy)
        self.norm = RMSNorm(c.norm_eps, self.dtype)
        self.lm_head = nn.Dense(c.vocab_size, use_bias=False, dtype=self.dtype)

    def embed(self, ids):
        """ids [B, L] int -> [B, L, D]."""
        return self.embed_tokens(ids)

    def logits(self, hidden):
        """hidden [B, S, D] (after the final norm) -> [B, S, vocab] in float32."""
        return self.lm_head(hidden).astype(jnp.float32)

    def __call__(self, embeds, key_mask, right_padded: bool = False):
        """embeds [B, S, D]; key_mask [B, S] bool (False = padding / dropped, never attended to).
        right_padded: the caller guarantees each row of key_mask is True then False (a prefix), so it is
        passed as key lengths (cuDNN masks those natively, without a [B, S, S] bias).
        Returns the final hidden states [B, S, D] after the last RMSNorm."""
        s = embeds.shape[1]
        if right_padded:
            mask, lengths = None, key_mask.sum(-1).astype(jnp.int32)
        else:
            mask, lengths = key_mask[:, None, None, :], None
        angles = rope_1d_angles(jnp.arange(s), self.cfg.width // self.cfg.heads, self.cfg.rope_theta)
        h = self.norm(self.layers(embeds.astype(self.dtype), mask, lengths, angles))
        if self.is_initializing():
            self.logits(h)   # create lm_head (part of the checkpoint and of the 7.54 B count)
        return h

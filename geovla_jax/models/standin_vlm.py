"""A small VLM with Prismatic's contract, used when `config.model.vlm.kind == 'standin'`.

It keeps the GeoVLA code paths (vision tokens that can be masked out, causal text decoding, the
cognition feature at the last real token) testable without the 7B backbones: a patch embedding of
the 6-channel pixel values followed by a causal transformer over [BOS, patches, text[1:]].
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from geovla_jax.models.attention import Block


def prismatic_sequence_mask(attention_mask, vision_mask, num_patches: int):
    """Key validity [B, 1+Nv+L-1] for the sequence [BOS, Nv patches, text[1:]]."""
    b = attention_mask.shape[0]
    vis = jnp.broadcast_to(vision_mask[:, None], (b, num_patches))
    return jnp.concatenate([attention_mask[:, :1], vis, attention_mask[:, 1:]], axis=1)


def last_true_index(mask):
    """Index of the last True entry per row of [B, N] (0 for an all-False row)."""
    n = mask.shape[-1]
    return jnp.max(jnp.where(mask, jnp.arange(n)[None], 0), axis=-1)


class StandinVLM(nn.Module):
    config: object  # config.model.vlm
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, pixel_values, input_ids, attention_mask, vision_mask=None, deterministic=True):
        c = self.config
        width, patch = c.llm.width, c.dino.patch_size
        b = input_ids.shape[0]
        if vision_mask is None:
            vision_mask = jnp.ones((b,), bool)
        patches = nn.Conv(width, (patch, patch), strides=patch, dtype=self.dtype, name="patch_embed")(
            pixel_values.astype(self.dtype))
        patches = patches.reshape(b, -1, width)
        nv = patches.shape[1]
        text = nn.Embed(c.llm.vocab_size, width, dtype=self.dtype, name="embed")(input_ids)
        seq = jnp.concatenate([text[:, :1], patches, text[:, 1:]], axis=1)
        n = seq.shape[1]
        seq = seq + self.param("pos_embedding", nn.initializers.normal(0.02), (n, width)).astype(self.dtype)
        keys = prismatic_sequence_mask(attention_mask.astype(bool), vision_mask, nv)
        causal = jnp.tril(jnp.ones((n, n), bool))
        mask = causal[None] & keys[:, None, :]
        for i in range(c.llm.depth):
            seq, _ = Block(c.llm.heads, 2, self.dtype, name=f"block{i}")(seq, None, mask)
        hidden = nn.LayerNorm(dtype=self.dtype, name="norm")(seq)
        last = last_true_index(keys)
        cognition = jnp.take_along_axis(hidden, last[:, None, None], axis=1)[:, 0]
        return {"hidden": hidden, "cognition": cognition}

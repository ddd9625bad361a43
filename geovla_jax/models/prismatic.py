"""Prismatic "dinosiglip-224px" VLM: DINOv2 ‖ SigLIP patch features -> fused GELU projector -> Llama-2.

The LLM sequence is Prismatic's: [BOS, Nv projected patch tokens, input_ids[:, 1:]]. Dropping the image
for a sample (`vision_mask[b] = False`, the `geo_only` mode) zeroes its vision tokens and removes them
from the attention keys, so nothing about that sample's output depends on its pixels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn
import ml_collections
import numpy as np

from geovla_jax.models.llama import Llama
from geovla_jax.models.vit import ViT, num_patches

DINO_MEAN, DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


def image_to_pixel_values(image):
    """uint8 [B, H, W, 3] -> float32 [B, H, W, 6]: DINOv2-normalised RGB ‖ SigLIP-normalised RGB."""
    if image.dtype != np.uint8 or image.shape[-1] != 3:
        raise ValueError(f"image_to_pixel_values: image must be uint8 [..., 3], got {image.dtype} {image.shape}")
    x = jnp.asarray(image, jnp.float32) / 255.0
    dino = (x - jnp.asarray(DINO_MEAN, jnp.float32)) / jnp.asarray(DINO_STD, jnp.float32)
    sig = (x - jnp.asarray(SIGLIP_MEAN, jnp.float32)) / jnp.asarray(SIGLIP_STD, jnp.float32)
    return jnp.concatenate([dino, sig], axis=-1)


class Projector(nn.Module):
    """Fused GELU MLP: [B, Nv, Cv] -> fc1 (hidden) -> GELU -> fc2 (D) -> GELU -> fc3 (D)."""
    hidden: int
    out: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        gelu = lambda y: jax.nn.gelu(y, approximate=False)   # torch nn.GELU()
        x = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        x = gelu(nn.Dense(self.out, dtype=self.dtype, name="fc2")(x))
        return nn.Dense(self.out, dtype=self.dtype, name="fc3")(x)


class PrismaticVLM(nn.Module):
    """config: `config.model.vlm`. Param collections: dino, siglip, projector, llm (float32 as trained;
    the policy casts them once); `dtype` is the compute dtype, `attention` the attention kernel
    (attention.dot_product_attention), `fused` the inference form of the LLM blocks (llama.LlamaBlock).

    Layer stacks follow vlm.scan_layers and vlm.remat (+ vlm.remat_policy; vlm.remat_vision = False
    keeps the ViTs out of remat, e.g. when they are frozen or memory allows)."""
    config: ml_collections.ConfigDict
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"
    fused: bool = False

    def setup(self):
        c = self.config
        if num_patches(c.dino) != num_patches(c.siglip):
            raise ValueError(f"vlm config: dino gives {num_patches(c.dino)} patches, siglip {num_patches(c.siglip)}")
        scan, remat, policy = c.scan_layers, c.remat, c.remat_policy
        vit_remat = remat and c.remat_vision
        self.dino = ViT(c.dino, self.dtype, scan, vit_remat, policy, self.attention)
        self.siglip = ViT(c.siglip, self.dtype, scan, vit_remat, policy, self.attention)
        self.projector = Projector(c.projector_hidden, c.llm.width, self.dtype)
        self.llm = Llama(c.llm, self.dtype, scan, remat, policy, self.attention, self.fused)

    def vision_features(self, pixel_values):
        """pixel_values [B, H, W, 6] -> DINOv2 ‖ SigLIP patch features [B, Nv, Cv] (before the projector)."""
        if pixel_values.ndim != 4 or pixel_values.shape[-1] != 6:
            raise ValueError(f"PrismaticVLM: pixel_values must be [B, H, W, 6], got {pixel_values.shape}")
        return jnp.concatenate([self.dino(pixel_values[..., :3]), self.siglip(pixel_values[..., 3:])], axis=-1)

    def vision_tokens(self, pixel_values):
        """pixel_values [B, H, W, 6] -> projected patch tokens [B, Nv, D]."""
        return self.projector(self.vision_features(pixel_values))

    def __call__(self, pixel_values, input_ids, attention_mask, vision_mask=None, deterministic=True,
                 right_padded=False):
        """pixel_values [B, H, W, 6] float; input_ids [B, L] int (BOS first); attention_mask [B, L] bool;
        vision_mask [B] bool or None (False = image dropped). No dropout, so `deterministic` is unused.
        right_padded: the caller guarantees attention_mask rows are True then False (the tokenizer's
        padding) and vision_mask is None, so the LLM masks keys by length (see Llama).

        Returns {'hidden': [B, 1+Nv+L-1, D] final hidden states, 'cognition': [B, D] the hidden state at
        the last position whose mask is True}."""
        del deterministic
        return self.language(self.vision_features(pixel_values), input_ids, attention_mask, vision_mask,
                             right_padded)

    def language(self, features, input_ids, attention_mask, vision_mask=None, right_padded=False):
        """The projector and the LLM over Prismatic's sequence, from `vision_features` [B, Nv, Cv]; the
        other arguments and the result as in `__call__`."""
        b, length = input_ids.shape
        if attention_mask.shape != (b, length):
            raise ValueError(f"PrismaticVLM: attention_mask {attention_mask.shape} != input_ids {input_ids.shape}")
        if right_padded and vision_mask is not None:
            raise ValueError("PrismaticVLM: right_padded=True needs vision_mask=None (a dropped image is a hole "
                             "in the key mask, not padding)")
        vis = self.projector(features)
        nv = vis.shape[1]
        attention_mask = attention_mask.astype(bool)
        vis_keep = jnp.ones((b,), bool) if vision_mask is None else jnp.asarray(vision_mask, bool).reshape(b)
        if vision_mask is not None:
            vis = jnp.where(vis_keep[:, None, None], vis, jnp.zeros_like(vis))
        txt = self.llm.embed(input_ids)
        embeds = jnp.concatenate([txt[:, :1], vis.astype(txt.dtype), txt[:, 1:]], axis=1)
        mask = jnp.concatenate([attention_mask[:, :1], jnp.broadcast_to(vis_keep[:, None], (b, nv)),
                                attention_mask[:, 1:]], axis=1)
        hidden = self.llm(embeds, mask, right_padded)
        last = jnp.max(jnp.where(mask, jnp.arange(mask.shape[1]), 0), axis=1)
        cognition = jnp.take_along_axis(hidden, last[:, None, None], axis=1)[:, 0]
        return {"hidden": hidden, "cognition": cognition}

    def logits(self, hidden):
        """hidden [B, S, D] -> LM logits [B, S, vocab] float32 (lm_head; unused by GeoVLA's action head)."""
        return self.llm.logits(hidden)

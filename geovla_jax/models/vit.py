"""Vision Transformers of Prismatic's fused backbone: DINOv2 (+4 registers, LayerScale) and SigLIP.

Both follow timm's `VisionTransformer` exactly (pre-norm blocks, fused qkv with bias, LayerNorm eps 1e-6,
position embedding over the patch tokens only), so an OpenVLA checkpoint maps onto it tensor by tensor.
Prismatic uses the output of the second-to-last block (`feature_layer=-2`), without the final norm and
without the CLS/register tokens. The blocks after the feature layer and the final norm are still created
at init (they are part of the checkpoint and of the 7.54 B parameter count) but never run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn
import ml_collections

from geovla_jax.models.attention import dot_product_attention
from geovla_jax.models.layer_stack import BlockStack

LN_EPS = 1e-6   # timm's ViT LayerNorm


def activation(name: str):
    """'gelu' (exact erf; timm's default, used by both OpenVLA backbones) or 'gelu_tanh'."""
    if name == "gelu":
        return lambda x: jax.nn.gelu(x, approximate=False)
    if name == "gelu_tanh":
        return lambda x: jax.nn.gelu(x, approximate=True)
    raise ValueError(f"vit config: unknown act {name!r}; use 'gelu' or 'gelu_tanh'")


class LayerScale(nn.Module):
    """Per-channel residual-branch scale (timm `gamma`, OpenVLA `scale_factor`)."""
    dim: int

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.constant(1e-5), (self.dim,))
        return x * scale.astype(x.dtype)


class ViTBlock(nn.Module):
    """Pre-norm block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x)). x [B, N, D]."""
    width: int
    heads: int
    mlp_dim: int
    layerscale: bool
    act: str
    dtype: jnp.dtype
    attention: str = "xla"

    @nn.compact
    def __call__(self, x):
        b, n, d = x.shape
        hd = d // self.heads
        dense = lambda f, name: nn.Dense(f, dtype=self.dtype, name=name)
        norm = lambda name: nn.LayerNorm(LN_EPS, dtype=self.dtype, name=name)

        h = norm("norm1")(x)
        qkv = dense(3 * d, "qkv")(h).reshape(b, n, 3, self.heads, hd)   # timm order: q | k | v, head-major
        o = dot_product_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], implementation=self.attention)
        h = dense(d, "proj")(o.reshape(b, n, d))
        if self.layerscale:
            h = LayerScale(d, name="ls1")(h)
        x = x + h

        h = norm("norm2")(x)
        h = dense(d, "fc2")(activation(self.act)(dense(self.mlp_dim, "fc1")(h)))
        if self.layerscale:
            h = LayerScale(d, name="ls2")(h)
        return x + h, None


def num_patches(cfg: ml_collections.ConfigDict) -> int:
    if cfg.image_size % cfg.patch_size:
        raise ValueError(f"vit config: image_size {cfg.image_size} is not a multiple of patch_size {cfg.patch_size}")
    return (cfg.image_size // cfg.patch_size) ** 2


def feature_depth(cfg: ml_collections.ConfigDict) -> int:
    """Number of blocks that run: feature_layer -2 of 24 blocks -> 23 (timm `get_intermediate_layers(n={22})`)."""
    k = cfg.depth + 1 + cfg.feature_layer if cfg.feature_layer < 0 else cfg.feature_layer + 1
    if not 1 <= k <= cfg.depth:
        raise ValueError(f"vit config: feature_layer {cfg.feature_layer} out of range for depth {cfg.depth}")
    return k


class ViT(nn.Module):
    """Patch features of one backbone. images [B, H, W, 3] (normalised) -> [B, Np, width] (Np = (H/patch)^2).

    cfg: a `config.model.vlm.dino|siglip` ConfigDict (width, depth, heads, mlp_dim, patch_size, image_size,
    num_registers, layerscale, class_token, feature_layer, optional act = 'gelu'). scan / remat /
    remat_policy: see layer_stack.BlockStack; attention: the kernel (attention.dot_product_attention).
    """
    cfg: ml_collections.ConfigDict
    dtype: jnp.dtype = jnp.float32
    scan: bool = True
    remat: bool = False
    remat_policy: str = "nothing_saveable"
    attention: str = "xla"

    @nn.compact
    def __call__(self, images):
        c = self.cfg
        b, hgt, wid, ch = images.shape
        if (hgt, wid) != (c.image_size, c.image_size) or ch != 3:
            raise ValueError(f"ViT: images have shape {images.shape}, expected [B, {c.image_size}, {c.image_size}, 3]")
        d, p = c.width, c.patch_size
        x = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype, name="patch_embed")(images)
        x = x.reshape(b, -1, d)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, num_patches(c), d))
        x = x + pos.astype(x.dtype)
        prefix = []
        if c.class_token:
            prefix.append(self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, d)))
        if c.num_registers:
            prefix.append(self.param("reg_token", nn.initializers.normal(1e-6), (1, c.num_registers, d)))
        n_prefix = sum(t.shape[1] for t in prefix)
        if prefix:
            x = jnp.concatenate([jnp.broadcast_to(t.astype(x.dtype), (b,) + t.shape[1:]) for t in prefix] + [x], 1)

        kw = dict(width=d, heads=c.heads, mlp_dim=c.mlp_dim, layerscale=c.layerscale,
                  act=c.act, dtype=self.dtype, attention=self.attention)
        k = feature_depth(c)
        x = BlockStack(ViTBlock, k, kw, self.scan, self.remat, self.remat_policy, name="blocks")(x)
        if self.is_initializing():
            # Unused at run time; created so the params mirror the checkpoint (see module docstring).
            tail = x
            if c.depth > k:
                tail = BlockStack(ViTBlock, c.depth - k, kw, self.scan, False, name="blocks_tail")(tail)
            nn.LayerNorm(LN_EPS, dtype=self.dtype, name="norm")(tail)
        return x[:, n_prefix:]

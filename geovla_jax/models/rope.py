"""Rotary position embeddings: 1D (token index, as in Llama) and 3D (continuous xyz, for the PEN).

Both are expressed as rotation *angles* per channel pair, so one `apply_rotary` serves both. Pairs
are (x[..., :D/2], x[..., D/2:]) — the half-split layout of HF Llama, so that imported weights need
no permutation. A rotation by angle θ(p) on queries and keys makes q·k depend only on θ(p_q) − θ(p_k),
i.e. on relative positions when θ is linear in p.
"""

from __future__ import annotations

import jax.numpy as jnp


def rotary_frequencies(num_pairs: int, base: float):
    """Inverse wavelengths 1 / base^(2k / 2·num_pairs), k = 0..num_pairs-1, [num_pairs] (HF Llama's formula)."""
    return 1.0 / (base ** (jnp.arange(0, 2 * num_pairs, 2, dtype=jnp.float32) / (2 * num_pairs)))


def rope_1d_angles(positions, head_dim: int, base: float = 10000.0):
    """Angles [.., N, head_dim/2] for integer positions [.., N]."""
    freqs = rotary_frequencies(head_dim // 2, base)
    return positions.astype(jnp.float32)[..., None] * freqs


def axis_pair_counts(head_dim: int, num_axes: int = 3):
    """How many channel pairs each axis gets: head_dim/2 pairs split as evenly as possible."""
    pairs = head_dim // 2
    return tuple(pairs // num_axes + (i < pairs % num_axes) for i in range(num_axes))


def rope_3d_angles(positions, head_dim: int, base: float = 100.0, scale: float = 100.0):
    """Angles [.., N, head_dim/2] for continuous positions [.., N, 3] (metres, scaled by `scale`).

    The head dimension is split in three bands, one per axis; each band is an ordinary 1D RoPE over
    that coordinate, so the score between two points depends only on their offset (dx, dy, dz).
    """
    if head_dim % 2:
        raise ValueError(f"rope_3d_angles: head_dim must be even, got {head_dim}")
    bands = []
    for axis, pairs in enumerate(axis_pair_counts(head_dim)):
        if pairs == 0:
            continue
        freqs = rotary_frequencies(pairs, base)
        bands.append(positions[..., axis:axis + 1].astype(jnp.float32) * scale * freqs)
    return jnp.concatenate(bands, axis=-1)


def apply_rotary(x, angles):
    """Rotate x [B, N, H, D] by angles [B, N, D/2] or [N, D/2] (broadcast over heads), half-split pairs.

    Computed in float32 and cast back, so bf16 activations keep full-precision rotations.
    """
    half = x.shape[-1] // 2
    cos = jnp.cos(angles)[..., None, :]
    sin = jnp.sin(angles)[..., None, :]
    x32 = x.astype(jnp.float32)
    x1, x2 = x32[..., :half], x32[..., half:]
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)

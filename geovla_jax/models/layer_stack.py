"""A stack of identical transformer blocks, scanned (flat compile time) or unrolled, optionally rematerialised.

Shared by the ViTs and the Llama decoder so that both switch with the same two config flags
(`scan_layers`, `remat`). Param layout: scanned -> `layers/...` stacked on a leading [n] axis;
unrolled -> `layers_0/...`, `layers_1/...` (the loader in weights/openvla.py produces either).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn


class BlockStack(nn.Module):
    """`n` copies of `block` applied in sequence: x -> block_{n-1}(...block_0(x, *args)..., *args).

    A block is called as `block(x, *args) -> (x, None)` (the scan-carry convention); `args` are shared by
    all layers (masks, rotary tables) and are not differentiated through the carry.
    """
    block: Any              # an nn.Module class
    n: int
    block_kwargs: dict
    scan: bool = True
    remat: bool = False

    @nn.compact
    def __call__(self, x, *args):
        cls = self.block
        if self.remat:
            # prevent_cse is unnecessary inside scan (scan already blocks CSE) and costs speed.
            cls = nn.remat(cls, prevent_cse=not self.scan)
        if self.scan:
            cls = nn.scan(cls, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=(nn.broadcast,) * len(args), length=self.n)
            x, _ = cls(**self.block_kwargs, name="layers")(x, *args)
            return x
        for i in range(self.n):
            x, _ = cls(**self.block_kwargs, name=f"layers_{i}")(x, *args)
        return x

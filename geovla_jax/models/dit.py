"""3D-enhanced action expert (3DAE): a diffusion transformer whose FFNs are modality experts.

Tokens: [c_VL, c_P, (c_S), a_1..a_T]; condition tokens are Linear(feature) + t_emb, action tokens
Linear(a_t); a learned positional embedding covers all of them. Every FFN is a mixture of a `vl` and
a `geo` expert. Static routing (the paper's choice) weights the experts by the sample's modality
mode — a fixed rule, not learned — so the geometry expert trains on geometry-bearing samples even
though the pretrained VLM feature would otherwise dominate a learned router.

Modality modes (int [B]): 0 full, 1 vl_only (point map dropped), 2 geo_only (image dropped).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from geovla_jax.models.attention import Block, Mlp

MODE_FULL, MODE_VL_ONLY, MODE_GEO_ONLY = 0, 1, 2
MODE_NAMES = ("full", "vl_only", "geo_only")
EXPERT_NAMES = ("vl", "geo")


def static_route_weights(modes):
    """Expert weights [B, 2] (vl, geo): full -> (.5, .5), vl_only -> (1, 0), geo_only -> (0, 1)."""
    table = jnp.array([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]], jnp.float32)
    return table[modes]


def timestep_embedding(t, dim: int, max_period: float = 10000.0):
    """Sinusoidal embedding [B, dim] of (possibly fractional) timesteps t [B]."""
    half = dim // 2
    freqs = jnp.exp(-jnp.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class MoeFfn(nn.Module):
    """FFN mixture: routing 'static' (weights given), 'dynamic' (learned top-k router) or 'none'.

    fused: the inference form (serving/inference_form.py): the experts' fc1 kernels are one [W, E*hidden]
    matmul, and their fc2 kernels one [E*hidden, W] matmul over the gate-scaled hidden units, which
    computes sum_e g_e * expert_e(h) in two matmuls instead of 2E plus a stack and a contraction.
    """

    routing: str
    hidden: int
    num_experts: int = 2
    top_k: int = 1
    dtype: jnp.dtype = jnp.float32
    fused: bool = False

    @nn.compact
    def __call__(self, h, route_weights):
        zero = jnp.zeros((), jnp.float32)
        if self.routing == "none":
            return Mlp(self.hidden, self.dtype, name="dense")(h), zero
        aux = zero
        if self.routing == "static":
            gates = route_weights[:, None, :]                                     # [B, 1, E]
        elif self.routing == "dynamic":
            logits = nn.Dense(self.num_experts, dtype=jnp.float32, name="router")(h.astype(jnp.float32))
            probs = jax.nn.softmax(logits, axis=-1)                               # [B, N, E]
            kth = jnp.sort(probs, axis=-1)[..., -self.top_k][..., None]
            chosen = probs >= kth
            gates = jnp.where(chosen, probs, 0.0)
            gates = gates / gates.sum(-1, keepdims=True)
            # Switch-style balance: E * sum_e (fraction routed to e) * (mean router prob of e).
            frac = chosen.astype(jnp.float32).mean(axis=(0, 1)) / self.top_k
            aux = self.num_experts * jnp.sum(frac * probs.mean(axis=(0, 1)))
        else:
            raise ValueError(f"dit.routing must be static|dynamic|none, got {self.routing!r}")
        gates = gates.astype(self.dtype)
        if self.fused:
            e, width = self.num_experts, h.shape[-1]
            a = nn.gelu(nn.Dense(e * self.hidden, dtype=self.dtype, name="experts_fc1")(h), approximate=True)
            a = (a.reshape(a.shape[:-1] + (e, self.hidden)) * gates[..., None]).reshape(a.shape)
            bias = self.param("experts_fc2_bias", nn.initializers.zeros, (e, width))
            out = nn.Dense(width, use_bias=False, dtype=self.dtype, name="experts_fc2")(a)
            return out + jnp.einsum("bne,ed->bnd", gates, bias.astype(self.dtype)), aux
        names = expert_names(self.num_experts)
        outs = jnp.stack([Mlp(self.hidden, self.dtype, name=f"expert_{n}")(h) for n in names], axis=-2)
        return jnp.einsum("bne,bned->bnd", gates.astype(outs.dtype), outs), aux


def expert_names(num_experts: int):
    return EXPERT_NAMES if num_experts == 2 else [str(i) for i in range(num_experts)]


class ActionExpert(nn.Module):
    """The 3DAE; `config` is config.model.dit. Predicts the noise ε on the T action tokens."""

    config: object
    action_dim: int
    chunk: int
    state_dim: int = 0
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"      # attention kernel (attention.dot_product_attention)
    fused: bool = False         # the inference form (fused q|k|v and expert matmuls)

    def setup(self):
        c = self.config
        w = c.width
        self.cond_vl = nn.Dense(w, dtype=self.dtype, name="cond_vl")
        self.cond_geo = nn.Dense(w, dtype=self.dtype, name="cond_geo")
        self.cond_state = nn.Dense(w, dtype=self.dtype, name="cond_state") if self.state_dim else None
        init = nn.initializers.normal(0.02)
        # Learned stand-ins: `missing_*` when a modality is dropped, `uncond_*` for guidance.
        self.missing = self.param("missing", init, (2, w))
        self.uncond = self.param("uncond", init, (3 if self.state_dim else 2, w))
        self.action_in = nn.Dense(w, dtype=self.dtype, name="action_in")
        n_tokens = (3 if self.state_dim else 2) + self.chunk
        self.pos_embedding = self.param("pos_embedding", init, (n_tokens, w))
        self.t_fc1 = nn.Dense(w, dtype=self.dtype, name="t_fc1")
        self.t_fc2 = nn.Dense(w, dtype=self.dtype, name="t_fc2")
        ffn = functools.partial(MoeFfn, c.routing, w * c.mlp_ratio, c.num_experts, c.dynamic_top_k, self.dtype,
                                self.fused)
        self.blocks = [Block(c.heads, c.mlp_ratio, self.dtype, ffn, self.attention, self.fused, name=f"block{i}")
                       for i in range(c.depth)]
        self.final_norm = nn.LayerNorm(dtype=self.dtype, name="final_norm")
        self.head = nn.Dense(self.action_dim, dtype=jnp.float32, name="head",
                             kernel_init=nn.initializers.zeros)

    def condition_tokens(self, f_vl, f_geo, modes, uncond, state=None):
        """[B, n_cond, W] condition tokens before the time embedding."""
        b = f_vl.shape[0]
        c_vl = self.cond_vl(f_vl.astype(self.dtype))
        c_geo = self.cond_geo(f_geo.astype(self.dtype))
        c_vl = jnp.where((modes == MODE_GEO_ONLY)[:, None], self.missing[0].astype(self.dtype), c_vl)
        c_geo = jnp.where((modes == MODE_VL_ONLY)[:, None], self.missing[1].astype(self.dtype), c_geo)
        cond = [c_vl, c_geo]
        if self.state_dim:
            cond.append(self.cond_state(state.astype(self.dtype)))
        cond = jnp.stack(cond, axis=1)
        u = jnp.broadcast_to(self.uncond.astype(self.dtype)[None], (b,) + self.uncond.shape)
        return jnp.where(uncond[:, None, None], u, cond)

    def __call__(self, x_t, t, f_vl, f_geo, modes, uncond, state=None):
        """x_t [B,T,A], t [B] int, f_vl [B,Dvl], f_geo [B,Dp], modes [B], uncond [B] bool -> (ε [B,T,A], aux)."""
        c = self.config
        t_emb = self.t_fc2(nn.silu(self.t_fc1(timestep_embedding(t, c.time_embed_dim).astype(self.dtype))))
        cond = self.condition_tokens(f_vl, f_geo, modes, uncond, state) + t_emb[:, None]
        acts = self.action_in(x_t.astype(self.dtype))
        x = jnp.concatenate([cond, acts], axis=1) + self.pos_embedding.astype(self.dtype)[None]
        if c.routing == "static":
            weights = static_route_weights(modes)
        else:
            weights = jnp.zeros((x.shape[0], c.num_experts), jnp.float32)
        aux = jnp.zeros((), jnp.float32)
        for block in self.blocks:
            x, a = block(x, ffn_args=(weights,))
            aux = aux + a
        x = self.final_norm(x[:, cond.shape[1]:])
        return self.head(x).astype(jnp.float32), aux / len(self.blocks)

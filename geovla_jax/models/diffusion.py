"""DDPM training and DDIM sampling for action chunks (numbers: docs/architecture.md §5).

The schedule is a pytree, so it passes through `jax.jit`. Sampling is a `lax.fori_loop` (one compiled
body however many steps) or the same steps unrolled into straight-line code (longer compile; no loop
on the device, so XLA can put all steps' kernels in one CUDA graph and fold the per-step constants).
Either way `policy.act` stays a single jit.
"""

from __future__ import annotations

import math
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class Schedule:
    betas: jax.Array            # [N]
    alphas_cumprod: jax.Array   # [N]  ᾱ_t = prod_{s<=t} (1 - β_s)

    @property
    def num_train_steps(self) -> int:
        return self.betas.shape[0]


def squaredcos_alpha_bar(s):
    """The cosine schedule's ᾱ(s) for s in [0, 1] (Nichol & Dhariwal), numpy."""
    return np.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def make_betas(num_train_steps: int, kind: str) -> np.ndarray:
    """β_1..β_N in float64 for 'squaredcos_cap_v2' (capped at 0.999) or 'linear' (1e-4 .. 0.02)."""
    if kind == "squaredcos_cap_v2":
        s = np.arange(num_train_steps + 1, dtype=np.float64) / num_train_steps
        ab = squaredcos_alpha_bar(s)
        return np.minimum(1.0 - ab[1:] / ab[:-1], 0.999)
    if kind == "linear":
        return np.linspace(1e-4, 0.02, num_train_steps, dtype=np.float64)
    raise ValueError(f"diffusion schedule must be 'squaredcos_cap_v2' or 'linear', got {kind!r}")


def make_schedule(num_train_steps: int = 100, kind: str = "squaredcos_cap_v2") -> Schedule:
    betas = make_betas(num_train_steps, kind)
    return Schedule(betas=jnp.asarray(betas, jnp.float32),
                    alphas_cumprod=jnp.asarray(np.cumprod(1.0 - betas), jnp.float32))


def add_noise(sched: Schedule, x0, noise, t):
    """q(x_t | x_0): sqrt(ᾱ_t) x0 + sqrt(1 - ᾱ_t) ε, with t int [B] broadcast over the rest."""
    ab = sched.alphas_cumprod[t].reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * noise


def sample_timesteps(rng, sched: Schedule, shape):
    return jax.random.randint(rng, shape, 0, sched.num_train_steps)


def epsilon_loss(eps_pred, eps, mask=None):
    """Mean squared error over [B, T, A]; `mask` [B, T] drops steps padded past the episode end."""
    err = jnp.square(eps_pred.astype(jnp.float32) - eps.astype(jnp.float32))
    if mask is None:
        return err.mean()
    w = mask.astype(jnp.float32)[..., None]
    return (err * w).sum() / jnp.maximum(w.sum() * err.shape[-1], 1.0)


def ddim_timesteps(num_train_steps: int, num_steps: int) -> np.ndarray:
    """Descending timesteps with 'leading' spacing: 90, 80, ..., 0 for 10 of 100."""
    if not 1 <= num_steps <= num_train_steps:
        raise ValueError(f"ddim num_steps must be in [1, {num_train_steps}], got {num_steps}")
    ratio = num_train_steps // num_steps
    return (np.arange(num_steps) * ratio)[::-1].copy()


def ddim_step(sched: Schedule, x_t, eps, t, t_prev, clip_x0=None):
    """One deterministic (η = 0) DDIM update; t_prev < 0 means ᾱ_prev = 1 (the final step)."""
    ab = sched.alphas_cumprod[t]
    ab_prev = jnp.where(t_prev >= 0, sched.alphas_cumprod[jnp.maximum(t_prev, 0)], 1.0)
    x0 = (x_t - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)
    if clip_x0 is not None:
        x0 = jnp.clip(x0, -clip_x0, clip_x0)
    return jnp.sqrt(ab_prev) * x0 + jnp.sqrt(1.0 - ab_prev) * eps


DDIM_LOOPS = ("fori", "unrolled")


def ddim_sample(eps_fn: Callable, x_T, sched: Schedule, num_steps: int = 10, clip_x0=None, loop: str = "fori"):
    """Run DDIM from x_T [B, ...]; eps_fn(x_t, t) -> ε with t an int32 array [B]. Jittable.

    loop: 'fori' (lax.fori_loop) or 'unrolled' (a Python loop over the steps); the numbers are the same.
    """
    if loop not in DDIM_LOOPS:
        raise ValueError(f"model.inference.ddim_loop must be one of {DDIM_LOOPS}, got {loop!r}")
    steps = ddim_timesteps(sched.num_train_steps, num_steps)
    steps_device = jnp.asarray(steps, jnp.int32)
    ratio = sched.num_train_steps // num_steps
    batch = x_T.shape[0]

    def body(i, x):
        t = steps_device[i] if loop == "fori" else jnp.int32(steps[i])
        eps = eps_fn(x, jnp.full((batch,), t, jnp.int32))
        return ddim_step(sched, x, eps, t, t - ratio, clip_x0)

    if loop == "unrolled":
        x = x_T
        for i in range(num_steps):
            x = body(i, x)
        return x
    return jax.lax.fori_loop(0, num_steps, body, x_T)

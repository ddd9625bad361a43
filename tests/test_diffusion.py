"""Schedules against their closed forms; DDIM with an exact noise oracle recovers x0."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.models import diffusion


@pytest.mark.parametrize("t", [0, 1, 17, 50, 98, 99])
def test_squaredcos_schedule_matches_closed_form(t):
    sched = diffusion.make_schedule(100, "squaredcos_cap_v2")
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    beta = min(1 - f((t + 1) / 100) / f(t / 100), 0.999)
    np.testing.assert_allclose(float(sched.betas[t]), beta, rtol=1e-5)
    # cumulative product telescopes to ᾱ(t+1)/ᾱ(0) wherever the cap is inactive
    if t < 99:
        np.testing.assert_allclose(float(sched.alphas_cumprod[t]), f((t + 1) / 100) / f(0), rtol=1e-4)


def test_linear_schedule_endpoints_and_cumprod():
    sched = diffusion.make_schedule(1000, "linear")
    np.testing.assert_allclose(float(sched.betas[0]), 1e-4, rtol=1e-5)
    np.testing.assert_allclose(float(sched.betas[-1]), 0.02, rtol=1e-5)
    betas = np.linspace(1e-4, 0.02, 1000)
    np.testing.assert_allclose(float(sched.alphas_cumprod[499]), np.prod(1 - betas[:500]), rtol=1e-4)


def test_unknown_schedule_is_named_in_the_error():
    with pytest.raises(ValueError, match="cosine_typo"):
        diffusion.make_schedule(100, "cosine_typo")


def test_ddim_timesteps_are_leading_spaced():
    np.testing.assert_array_equal(diffusion.ddim_timesteps(100, 10), np.arange(90, -1, -10))
    np.testing.assert_array_equal(diffusion.ddim_timesteps(100, 4), [75, 50, 25, 0])


@pytest.mark.parametrize("num_steps,loop", [(1, "fori"), (10, "fori"), (25, "fori"), (10, "unrolled")])
def test_ddim_with_exact_noise_oracle_recovers_x0(num_steps, loop):
    sched = diffusion.make_schedule(100, "squaredcos_cap_v2")
    x0 = jax.random.uniform(jax.random.PRNGKey(0), (3, 16, 7), minval=-1, maxval=1)
    calls = []

    def oracle(x_t, t):
        calls.append(t.shape)
        ab = sched.alphas_cumprod[t][:, None, None]
        return (x_t - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)

    x_T = jax.random.normal(jax.random.PRNGKey(1), x0.shape)
    out = jax.jit(lambda x: diffusion.ddim_sample(oracle, x, sched, num_steps, loop=loop))(x_T)
    np.testing.assert_allclose(out, x0, atol=1e-4)
    assert calls[0] == (3,)


def test_unrolled_and_fori_ddim_loops_give_the_same_samples():
    sched = diffusion.make_schedule(100)
    eps_fn = lambda x, t: jnp.tanh(x * (1.0 + t[:, None, None] / 50.0))    # any t-dependent network
    x_T = jax.random.normal(jax.random.PRNGKey(2), (2, 16, 7))
    run = lambda loop: jax.jit(lambda x: diffusion.ddim_sample(eps_fn, x, sched, 10, loop=loop))(x_T)
    np.testing.assert_allclose(run("unrolled"), run("fori"), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="ddim_loop.*while"):
        diffusion.ddim_sample(eps_fn, x_T, sched, 10, loop="while")


def test_add_noise_matches_definition_and_loss_respects_mask():
    sched = diffusion.make_schedule(100)
    x0 = jnp.ones((2, 4, 3))
    eps = jnp.full((2, 4, 3), 2.0)
    t = jnp.array([0, 99])
    xt = diffusion.add_noise(sched, x0, eps, t)
    ab = np.asarray(sched.alphas_cumprod)[[0, 99]]
    np.testing.assert_allclose(xt[:, 0, 0], np.sqrt(ab) + 2 * np.sqrt(1 - ab), rtol=1e-5)
    pred = eps.at[:, 2:].add(10.0)
    mask = jnp.array([[True, True, False, False]] * 2)
    assert float(diffusion.epsilon_loss(pred, eps, mask)) == 0.0
    assert float(diffusion.epsilon_loss(pred, eps)) == pytest.approx(50.0)

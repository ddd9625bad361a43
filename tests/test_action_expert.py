"""3DAE: static routing isolates the experts, full = mean of experts, dynamic routing and its balance loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.models.dit import MODE_FULL, MODE_GEO_ONLY, MODE_VL_ONLY, MoeFfn
from geovla_jax.models.geovla import compute_loss


def _expert_grads(grads):
    """Sum of |grad| over every vl and every geo expert parameter of the action expert."""
    total = {"vl": 0.0, "geo": 0.0}
    flat = jax.tree_util.tree_flatten_with_path(grads["params"]["action_expert"])[0]
    for path, g in flat:
        names = [getattr(k, "key", "") for k in path]
        for e in total:
            if f"expert_{e}" in names:
                total[e] += float(jnp.abs(g).sum())
    return total


@pytest.fixture(scope="module")
def grad_fn(tiny_config, tiny_model):
    model, _ = tiny_model
    return jax.jit(jax.grad(lambda p, b, r, m: compute_loss(model, p, b, r, tiny_config, modes=m)[0]))


@pytest.mark.parametrize("mode,zero,nonzero", [(MODE_VL_ONLY, "geo", "vl"), (MODE_GEO_ONLY, "vl", "geo")])
def test_static_routing_gives_the_unused_expert_exactly_zero_gradient(tiny_model, tiny_batch, grad_fn,
                                                                      mode, zero, nonzero):
    _, params = tiny_model
    modes = jnp.full((tiny_batch["image"].shape[0],), mode, jnp.int32)
    g = _expert_grads(grad_fn(params, tiny_batch, jax.random.PRNGKey(0), modes))
    assert g[zero] == 0.0
    assert g[nonzero] > 0.0


def test_full_mode_trains_both_experts(tiny_model, tiny_batch, grad_fn):
    _, params = tiny_model
    modes = jnp.full((tiny_batch["image"].shape[0],), MODE_FULL, jnp.int32)
    g = _expert_grads(grad_fn(params, tiny_batch, jax.random.PRNGKey(0), modes))
    assert g["vl"] > 0.0 and g["geo"] > 0.0


@pytest.fixture(scope="module")
def moe_inputs():
    h = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 16))
    return h


def test_full_routing_equals_the_mean_of_both_experts(moe_inputs):
    ffn = MoeFfn("static", 32)
    params = ffn.init(jax.random.PRNGKey(1), moe_inputs, jnp.ones((3, 2)) * 0.5)
    run = lambda w: ffn.apply(params, moe_inputs, jnp.broadcast_to(jnp.asarray(w, jnp.float32), (3, 2)))[0]
    full, vl, geo = run([0.5, 0.5]), run([1.0, 0.0]), run([0.0, 1.0])
    np.testing.assert_allclose(full, 0.5 * (vl + geo), atol=1e-6)
    assert float(jnp.abs(vl - geo).max()) > 1e-3


def test_dynamic_top1_routing_uses_one_expert_per_token_and_balance_loss_bounds(moe_inputs):
    ffn = MoeFfn("dynamic", 32, top_k=1)
    params = ffn.init(jax.random.PRNGKey(2), moe_inputs, None)
    out, aux = ffn.apply(params, moe_inputs, None)
    # recompute each expert separately and check each token took exactly its argmax expert
    p = params["params"]
    logits = moe_inputs @ p["router"]["kernel"] + p["router"]["bias"]
    choice = jnp.argmax(logits, -1)
    vl = MoeFfn("static", 32).apply({"params": {k: v for k, v in p.items() if k != "router"}},
                                    moe_inputs, jnp.tile(jnp.array([[1.0, 0.0]]), (3, 1)))[0]
    geo = MoeFfn("static", 32).apply({"params": {k: v for k, v in p.items() if k != "router"}},
                                     moe_inputs, jnp.tile(jnp.array([[0.0, 1.0]]), (3, 1)))[0]
    expected = jnp.where((choice == 0)[..., None], vl, geo)
    np.testing.assert_allclose(out, expected, atol=1e-5)
    # Switch balance loss is >= 1 with equality only for a perfectly balanced router
    assert float(aux) >= 1.0 - 1e-6


@pytest.mark.parametrize("routing", ["static", "dynamic"])
def test_fused_experts_compute_the_unfused_mixture(moe_inputs, routing):
    from geovla_jax.serving.inference_form import fuse_projections

    weights = jnp.array([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]])
    ffn = MoeFfn(routing, 32)
    params = ffn.init(jax.random.PRNGKey(4), moe_inputs, weights)
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(5), x.shape), params)  # non-zero biases
    fused = fuse_projections(params)
    assert {"experts_fc1", "experts_fc2", "experts_fc2_bias"} <= set(fused["params"])
    assert not any(k.startswith("expert_") for k in fused["params"])
    want, aux = ffn.apply(params, moe_inputs, weights)
    got, aux_fused = MoeFfn(routing, 32, fused=True).apply(fused, moe_inputs, weights)
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(aux_fused, aux, atol=1e-6)


def test_no_moe_routing_has_a_single_dense_ffn(moe_inputs):
    ffn = MoeFfn("none", 32)
    params = ffn.init(jax.random.PRNGKey(3), moe_inputs, None)
    assert set(params["params"]) == {"dense"}
    with pytest.raises(ValueError, match="sparse"):
        MoeFfn("sparse", 32).init(jax.random.PRNGKey(3), moe_inputs, None)


def test_state_condition_token_carries_the_state_and_is_dropped_under_uncond(tiny_config):
    from geovla_jax.models.dit import ActionExpert
    expert = ActionExpert(tiny_config.model.dit, action_dim=7, chunk=16, state_dim=3)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 16, 7))
    t = jnp.array([5, 50])
    f_vl, f_geo = jnp.ones((2, 8)), jnp.ones((2, 6))
    modes, cond = jnp.zeros((2,), jnp.int32), jnp.zeros((2,), bool)
    s1, s2 = jnp.zeros((2, 3)), jnp.ones((2, 3))
    params = expert.init(jax.random.PRNGKey(1), x, t, f_vl, f_geo, modes, cond, s1)
    head = params["params"]["head"]
    head["kernel"] = jax.random.normal(jax.random.PRNGKey(2), head["kernel"].shape)
    run = lambda s, u: expert.apply(params, x, t, f_vl, f_geo, modes, u, s)[0]
    assert float(jnp.abs(run(s1, cond) - run(s2, cond)).max()) > 1e-4
    unc = jnp.ones((2,), bool)
    np.testing.assert_array_equal(run(s1, unc), run(s2, unc))  # guidance's uncond branch ignores the state

"""PrismaticVLM properties: 7B size and lowering on abstract shapes, the dropped-image mode, padding,
layer scan vs unrolled, mixed precision, and the pixel normalisation."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.configs import libero
from geovla_jax.models import prismatic
from geovla_jax.models.prismatic import PrismaticVLM, image_to_pixel_values
from geovla_jax.models.layer_stack import unstack_layers

B, L = 2, 6


def _inputs(vlm_cfg, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (B, vlm_cfg.image_size, vlm_cfg.image_size, 3), dtype=np.uint8)
    ids = rng.integers(3, vlm_cfg.llm.vocab_size, (B, L)).astype(np.int32)
    mask = np.ones((B, L), bool)
    mask[1, 3:] = False
    return np.asarray(image_to_pixel_values(img)), ids, mask


def _abstract(vlm_cfg, dtype):
    s = vlm_cfg.image_size
    args = (jax.ShapeDtypeStruct((1, s, s, 6), jnp.float32), jax.ShapeDtypeStruct((1, 8), jnp.int32),
            jax.ShapeDtypeStruct((1, 8), jnp.bool_))
    model = PrismaticVLM(vlm_cfg, dtype=dtype)
    return model, args, jax.eval_shape(model.init, jax.random.PRNGKey(0), *args)


@pytest.fixture(scope="module")
def tiny():
    cfg = libero.get_config("tiny").model.vlm
    model = PrismaticVLM(cfg)
    pv, ids, mask = _inputs(cfg)
    params = jax.jit(model.init)(jax.random.PRNGKey(0), pv, ids, mask)
    return dict(cfg=cfg, model=model, params=params, apply=jax.jit(model.apply), pv=pv, ids=ids, mask=mask)


def test_7b_parameter_count_matches_openvla_published_7_54b():
    _, _, variables = _abstract(libero.get_config("paper").model.vlm, jnp.bfloat16)
    counts = {k: sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(v))
              for k, v in variables["params"].items()}
    assert set(counts) == {"dino", "siglip", "projector", "llm"}
    assert abs(sum(counts.values()) - 7.54e9) <= 0.005 * 7.54e9, counts
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(variables))


def test_7b_bf16_forward_lowers_on_abstract_shapes():
    cfg = libero.get_config("paper").model.vlm
    model, args, variables = _abstract(cfg, jnp.bfloat16)
    lowered = jax.jit(model.apply).lower(variables, *args)
    out = jax.eval_shape(model.apply, variables, *args)
    assert out["hidden"].shape == (1, 1 + 256 + 7, 4096) and out["hidden"].dtype == jnp.bfloat16
    assert out["cognition"].shape == (1, 4096)
    assert "bf16" in lowered.as_text()


def test_dropped_image_makes_that_samples_output_independent_of_pixels(tiny):
    keep = np.array([True, False])
    other = -tiny["pv"][::-1]
    a = tiny["apply"](tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"], keep)
    b = tiny["apply"](tiny["params"], other, tiny["ids"], tiny["mask"], keep)
    for key in ("hidden", "cognition"):
        np.testing.assert_array_equal(a[key][1], b[key][1])
        assert np.max(np.abs(a[key][0] - b[key][0])) > 1e-3     # the kept image does matter


def test_padding_tokens_do_not_change_valid_positions_and_cognition_is_last_valid(tiny):
    ids2 = tiny["ids"].copy()
    ids2[1, 3:] = (ids2[1, 3:] + 7) % tiny["cfg"].llm.vocab_size     # change only padded tokens
    a = tiny["apply"](tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"])
    b = tiny["apply"](tiny["params"], tiny["pv"], ids2, tiny["mask"])
    nv = (tiny["cfg"].image_size // tiny["cfg"].dino.patch_size) ** 2
    last_valid = nv + 2     # BOS at 0, vision tokens 1..nv, valid text tokens 1..2 at nv+1, nv+2
    np.testing.assert_allclose(a["hidden"][1, :last_valid + 1], b["hidden"][1, :last_valid + 1], atol=1e-6)
    np.testing.assert_array_equal(a["cognition"][1], a["hidden"][1, last_valid])
    np.testing.assert_array_equal(a["cognition"][0], a["hidden"][0, -1])


def test_unrolled_layers_without_remat_compute_what_the_scanned_remat_stack_does(tiny):
    cfg = tiny["cfg"].copy_and_resolve_references()
    cfg.scan_layers, cfg.remat = False, False
    unrolled = unstack_layers(jax.tree_util.tree_map(np.asarray, tiny["params"]["params"]))
    a = tiny["apply"](tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"])
    b = jax.jit(PrismaticVLM(cfg).apply)({"params": unrolled}, tiny["pv"], tiny["ids"], tiny["mask"])
    np.testing.assert_allclose(a["hidden"], b["hidden"], atol=1e-5)


def test_right_padded_key_lengths_mask_exactly_like_the_key_mask(tiny):
    a = tiny["apply"](tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"])
    b = jax.jit(lambda *x: tiny["model"].apply(*x, right_padded=True))(tiny["params"], tiny["pv"], tiny["ids"],
                                                                        tiny["mask"])
    np.testing.assert_allclose(a["hidden"], b["hidden"], atol=1e-6)
    with pytest.raises(ValueError, match="right_padded"):
        tiny["model"].apply(tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"], np.ones(B, bool), right_padded=True)


@pytest.mark.slow
def test_remat_policy_reaches_the_blocks_and_keeps_the_gradient(tiny):
    cfg = tiny["cfg"].copy_and_resolve_references()
    cfg.remat_policy = "dots_with_no_batch_dims_saveable"
    model = PrismaticVLM(cfg)
    loss = lambda m: lambda p: jnp.sum(m.apply(p, tiny["pv"], tiny["ids"], tiny["mask"])["cognition"] ** 2)
    policies = lambda m: set(re.findall(r"policy=[^ \n,]*", str(jax.make_jaxpr(jax.grad(loss(m)))(tiny["params"]))))
    assert policies(model) and policies(model) != policies(tiny["model"])   # the policy is what remat sees
    got = jax.jit(jax.grad(loss(model)))(tiny["params"])
    want = jax.jit(jax.grad(loss(tiny["model"])))(tiny["params"])
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), got, want)
    cfg.remat_policy = "dots_typo"
    with pytest.raises(ValueError, match="remat_policy.*dots_typo"):
        jax.eval_shape(loss(PrismaticVLM(cfg)), tiny["params"])


def test_grads_reach_vision_only_through_kept_images(tiny):
    def loss(params, keep):
        out = tiny["model"].apply(params, tiny["pv"], tiny["ids"], tiny["mask"], keep)
        return jnp.sum(out["cognition"] ** 2)

    grad = jax.jit(jax.grad(loss))
    dropped = grad(tiny["params"], np.array([False, False]))["params"]
    kept = grad(tiny["params"], np.array([True, False]))["params"]
    for name in ("dino", "siglip", "projector"):
        assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree_util.tree_leaves(dropped[name])), name
        assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree_util.tree_leaves(kept[name])) > 0, name


def test_bf16_compute_keeps_fp32_params_and_tracks_fp32_output(tiny):
    model16 = PrismaticVLM(tiny["cfg"], dtype=jnp.bfloat16)
    out16 = jax.jit(model16.apply)(tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"])
    out32 = tiny["apply"](tiny["params"], tiny["pv"], tiny["ids"], tiny["mask"])
    assert out16["hidden"].dtype == jnp.bfloat16
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(tiny["params"]))
    err = np.abs(np.asarray(out16["hidden"], np.float32) - np.asarray(out32["hidden"]))
    assert np.mean(err) < 0.05 * np.mean(np.abs(np.asarray(out32["hidden"])))


def test_pixel_values_are_dinov2_then_siglip_normalised():
    img = np.array([[[[0, 128, 255]]]], np.uint8)
    pv = np.asarray(image_to_pixel_values(img))[0, 0, 0]
    x = np.array([0, 128, 255]) / 255.0
    np.testing.assert_allclose(pv[:3], (x - np.array(prismatic.DINO_MEAN)) / np.array(prismatic.DINO_STD), atol=1e-6)
    np.testing.assert_allclose(pv[3:], [-1.0, 128 / 127.5 - 1.0, 1.0], atol=1e-6)
    with pytest.raises(ValueError, match="uint8"):
        image_to_pixel_values(img.astype(np.float32))

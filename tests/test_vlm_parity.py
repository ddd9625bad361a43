"""Parity of the Flax Prismatic VLM with the PyTorch reference (timm ViTs, HF Llama) through load_vlm.

A tiny random DINOv2-reg4, SigLIP (with its attention-pool head) and Llama (grouped KV heads) are built
with timm/transformers, saved in OpenVLA's key layout as a two-shard checkpoint, loaded with
`openvla.load_vlm`, and compared in float32 (max abs error <= 1e-4).
"""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
safetensors_torch = pytest.importorskip("safetensors.torch")

import jax  # noqa: E402

from geovla_jax.models.prismatic import PrismaticVLM, Projector, image_to_pixel_values  # noqa: E402
from geovla_jax.models.vit import ViT  # noqa: E402
from geovla_jax.checkpoints import openvla  # noqa: E402

TOL = 1e-4
IMG = 32
DINO_ARGS = dict(patch_size=8, embed_dim=32, depth=3, num_heads=2, mlp_ratio=2.0)
SIGLIP_ARGS = dict(patch_size=8, embed_dim=48, depth=3, num_heads=2, mlp_ratio=2.0)
TEXT = dict(model_type="llama", vocab_size=320, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
            num_attention_heads=4, num_key_value_heads=2, rms_norm_eps=1e-5, rope_theta=500.0)


def _randomize(module, gen):
    """Replace every parameter by random values (timm/HF init zeros biases and LayerScale ~1e-5,
    which would hide mapping errors)."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            p.copy_(1.0 + 0.2 * noise if name.endswith(("norm.weight", "norm1.weight", "norm2.weight",
                                                           "layernorm.weight")) else 0.15 * noise)


class Reference:
    """The PyTorch Prismatic forward: DINOv2 ‖ SigLIP second-to-last block -> fused GELU MLP -> Llama."""

    def __init__(self):
        gen = torch.Generator().manual_seed(0)
        self.dino = timm.create_model("vit_large_patch14_reg4_dinov2", pretrained=False, num_classes=0,
                                      img_size=IMG, **DINO_ARGS).eval()
        self.siglip = timm.create_model("vit_so400m_patch14_siglip_224", pretrained=False, num_classes=0,
                                        img_size=IMG, **SIGLIP_ARGS).eval()
        cv = DINO_ARGS["embed_dim"] + SIGLIP_ARGS["embed_dim"]
        d = TEXT["hidden_size"]
        self.projector = torch.nn.ModuleDict(dict(fc1=torch.nn.Linear(cv, 4 * cv), fc2=torch.nn.Linear(4 * cv, d),
                                                  fc3=torch.nn.Linear(d, d)))
        cfg = transformers.LlamaConfig(**{k: v for k, v in TEXT.items() if k != "model_type"})
        cfg._attn_implementation = "eager"
        self.llm = transformers.LlamaForCausalLM(cfg).eval()
        for m in (self.dino, self.siglip, self.projector, self.llm):
            _randomize(m, gen)

    def features(self, vit, x_nhwc):
        x = torch.from_numpy(np.array(x_nhwc)).permute(0, 3, 1, 2)
        return vit.get_intermediate_layers(x, n={len(vit.blocks) - 2})[0]

    def project(self, feats):
        p = self.projector
        gelu = torch.nn.functional.gelu
        return p["fc3"](gelu(p["fc2"](gelu(p["fc1"](feats)))))

    def forward(self, pixel_values, ids, mask):
        pv = np.asarray(pixel_values)
        vis = self.project(torch.cat([self.features(self.dino, pv[..., :3]),
                                      self.features(self.siglip, pv[..., 3:])], -1))
        ids_t, mask_t = torch.from_numpy(np.asarray(ids)).long(), torch.from_numpy(np.asarray(mask))
        emb = self.llm.model.embed_tokens(ids_t)
        emb = torch.cat([emb[:, :1], vis, emb[:, 1:]], 1)
        full_mask = torch.cat([mask_t[:, :1], torch.ones(vis.shape[:2], dtype=torch.bool), mask_t[:, 1:]], 1)
        return self.llm.model(inputs_embeds=emb, attention_mask=full_mask.long()).last_hidden_state

    def save_openvla(self, path):
        """Two shards + index, keys as in openvla/openvla-7b (LayerScale `gamma` -> `scale_factor`)."""
        vision = {}
        for prefix, vit in (("vision_backbone.featurizer.", self.dino), ("vision_backbone.fused_featurizer.", self.siglip)):
            for k, v in vit.state_dict().items():
                vision[prefix + k.replace(".gamma", ".scale_factor")] = v.contiguous()
        vision.update({f"projector.{k}": v.contiguous() for k, v in self.projector.state_dict().items()})
        lang = {f"language_model.{k}": v.contiguous() for k, v in self.llm.state_dict().items()}
        shards = {"model-00001-of-00002.safetensors": vision, "model-00002-of-00002.safetensors": lang}
        for fname, sd in shards.items():
            safetensors_torch.save_file(sd, str(path / fname))
        weight_map = {k: fname for fname, sd in shards.items() for k in sd}
        (path / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
        (path / "config.json").write_text(json.dumps(dict(
            model_type="openvla", arch_specifier="no-align+fused-gelu-mlp", use_fused_vision_backbone=True,
            timm_model_ids=["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
            timm_override_act_layers=[None, None], image_sizes=[IMG, IMG],
            timm_model_args=[DINO_ARGS, SIGLIP_ARGS], text_config=TEXT, pad_token_id=TEXT["vocab_size"] - 1)))
        return weight_map


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    torch.manual_seed(0)
    ref = Reference()
    path = tmp_path_factory.mktemp("openvla_tiny")
    keys = ref.save_openvla(path)
    cfg, params = openvla.load_vlm(str(path))
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (2, IMG, IMG, 3), dtype=np.uint8)
    pixel_values = np.asarray(image_to_pixel_values(image))
    length = 7
    ids = rng.integers(0, TEXT["vocab_size"], (2, length)).astype(np.int32)
    mask = np.ones((2, length), bool)
    mask[1, 4:] = False                      # right padding on the second sample
    return dict(ref=ref, cfg=cfg, params=params, keys=keys, pixel_values=pixel_values, ids=ids, mask=mask)


def _max_err(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - b.detach().numpy().astype(np.float64))))


def test_checkpoint_has_siglip_head_that_loader_skips(setup):
    assert any(k.startswith("vision_backbone.fused_featurizer.attn_pool.") for k in setup["keys"])
    assert "attn_pool" not in str(jax.tree_util.tree_structure(setup["params"]))


@pytest.mark.parametrize("name", ["dino", "siglip"])
def test_backbone_features_match_timm_second_to_last_block(setup, name):
    cfg, pv = setup["cfg"], setup["pixel_values"]
    vit_cfg = cfg[name]
    x = pv[..., :3] if name == "dino" else pv[..., 3:]
    ours = jax.jit(ViT(vit_cfg).apply)({"params": setup["params"][name]}, x)
    ref = setup["ref"].features(getattr(setup["ref"], name), x)
    assert ours.shape == tuple(ref.shape) == (2, (IMG // 8) ** 2, vit_cfg.width)
    assert _max_err(ours, ref) <= TOL


def test_projector_matches_torch_fused_gelu_mlp(setup):
    cfg = setup["cfg"]
    feats = np.random.default_rng(1).normal(size=(2, 16, cfg.dino.width + cfg.siglip.width)).astype(np.float32)
    ours = Projector(cfg.projector_hidden, cfg.llm.width).apply({"params": setup["params"]["projector"]}, feats)
    assert _max_err(ours, setup["ref"].project(torch.from_numpy(feats))) <= TOL


def test_vlm_hidden_states_match_prismatic_reference(setup):
    out = jax.jit(PrismaticVLM(setup["cfg"]).apply)({"params": setup["params"]}, setup["pixel_values"],
                                                    setup["ids"], setup["mask"])
    ref = setup["ref"].forward(setup["pixel_values"], setup["ids"], setup["mask"])
    assert out["hidden"].shape == tuple(ref.shape) == (2, 1 + 16 + setup["ids"].shape[1] - 1, 64)
    assert _max_err(out["hidden"], ref) <= TOL
    # cognition = the last non-pad position: sample 0 ends at the sequence end, sample 1 at text token 3.
    last = [ref.shape[1] - 1, 1 + 16 + 3 - 1]
    assert _max_err(out["cognition"], ref[[0, 1], last]) <= TOL

"""Load an HF-format OpenVLA checkpoint (config.json + sharded safetensors) into PrismaticVLM params.

No torch. Two passes: (1) read every shard's header and check the full tensor list against what the
model expects, failing with the missing / unexpected / mis-shaped names before any data is read;
(2) copy tensors shard by shard from memory-mapped files into preallocated (layer-stacked) arrays, so
peak host memory is the size of the result, not twice the checkpoint.

Key layout (OpenVLA / Prismatic, timm + HF Llama names):
  vision_backbone.featurizer.*        DINOv2 (timm VisionTransformer; LayerScale `ls{1,2}.scale_factor`)
  vision_backbone.fused_featurizer.*  SigLIP (its `attn_pool.*` head is skipped: Prismatic never uses it)
  projector.fc{1,2,3}.{weight,bias}
  language_model.model.{embed_tokens, layers.N.*, norm}.weight, language_model.lm_head.weight (loaded)
Torch Linear weights [out, in] become Flax kernels [in, out]; conv [D, C, p, p] becomes [p, p, C, D].
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple, Optional

import ml_collections
import numpy as np

from geovla_jax.shared.errors import CheckpointError  # one class for OpenVLA and GeoVLA checkpoints
from geovla_jax.models.layer_stack import unstack_layers
from geovla_jax.models.vit import feature_depth, num_patches
from geovla_jax.checkpoints import safetensors_io

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
DINO_PREFIX = "vision_backbone.featurizer."
SIGLIP_PREFIX = "vision_backbone.fused_featurizer."

# timm architecture kwargs (as passed to timm.create_model) of the backbones OpenVLA names by id.
TIMM_ARCHS = {
    "vit_large_patch14_reg4_dinov2": dict(patch_size=14, embed_dim=1024, depth=24, num_heads=16,
                                          init_values=1e-5, reg_tokens=4, no_embed_class=True),
    "vit_so400m_patch14_siglip_224": dict(patch_size=14, embed_dim=1152, depth=27, num_heads=16,
                                          mlp_ratio=3.7362, class_token=False, global_pool="map"),
}
# Fields of HF `text_config` that OpenVLA omits take Llama-2-7B's values (meta-llama/Llama-2-7b-hf).
LLAMA2_7B = dict(vocab_size=32000, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                 num_attention_heads=32, num_key_value_heads=None, rms_norm_eps=1e-5, rope_theta=10000.0)
# Checkpoint tensors the model never uses.
SKIPPED_PREFIXES = tuple(p + s for p in (DINO_PREFIX, SIGLIP_PREFIX) for s in ("attn_pool.", "head.", "fc_norm."))
SKIPPED_SUFFIXES = (".rotary_emb.inv_freq",)


# ----------------------------------------------------------------------------------------------- config

def _vit_config(timm_id: str, overrides: dict, image_size: int, act: Optional[str]) -> ml_collections.ConfigDict:
    arch = timm_id.split(".")[0]
    if arch not in TIMM_ARCHS and not overrides:
        raise CheckpointError(f"config.json: timm_model_ids entry {timm_id!r} is not a known architecture "
                              f"({sorted(TIMM_ARCHS)}) and no timm_model_args give its sizes")
    kw = dict(TIMM_ARCHS.get(arch, {}), **overrides)
    for field in ("patch_size", "embed_dim", "depth", "num_heads"):
        if field not in kw:
            raise CheckpointError(f"config.json: backbone {timm_id!r} needs {field!r} in timm_model_args")
    class_token = kw.get("class_token", True)
    if class_token and not kw.get("no_embed_class", False):
        raise CheckpointError(f"config.json: backbone {timm_id!r} has a position embedding over its class token "
                              "(no_embed_class=False), which this ViT does not implement")
    if act not in (None, "gelu", "gelu_tanh"):
        raise CheckpointError(f"config.json: timm_override_act_layers {act!r} for {timm_id!r} is not supported")
    width = int(kw["embed_dim"])
    return ml_collections.ConfigDict(dict(
        timm_id=timm_id, width=width, depth=int(kw["depth"]), heads=int(kw["num_heads"]),
        mlp_dim=int(width * kw.get("mlp_ratio", 4.0)), patch_size=int(kw["patch_size"]), image_size=int(image_size),
        num_registers=int(kw.get("reg_tokens", 0)), layerscale=kw.get("init_values") is not None,
        class_token=bool(class_token), feature_layer=-2, act=act or "gelu"))


def _default_base() -> ml_collections.ConfigDict:
    """The non-architecture fields of `config.model.vlm` (remat, scan, text length, freezing): the paper
    config's, from configs/libero.py, the one source of every default."""
    from geovla_jax.configs import libero

    return ml_collections.ConfigDict(libero.get_config("paper").model.vlm.to_dict())


def vlm_config_from_openvla(cfg: dict, base: Optional[ml_collections.ConfigDict] = None) -> ml_collections.ConfigDict:
    """OpenVLA config.json (a dict) -> `config.model.vlm`-shaped ConfigDict.

    `base` supplies the non-architecture fields (remat, scan_layers, max_text_len, ...); its
    architecture fields are replaced. Tiny test checkpoints may add `timm_model_args`: one dict of timm
    `create_model` kwargs per backbone, overriding the sizes of its id."""
    ids = cfg.get("timm_model_ids")
    if not cfg.get("use_fused_vision_backbone", True) or not ids or len(ids) != 2:
        raise CheckpointError(f"config.json: need a fused backbone with two timm_model_ids, got {ids!r}")
    sizes = cfg.get("image_sizes", [224, 224])
    acts = cfg.get("timm_override_act_layers") or [None, None]
    overrides = cfg.get("timm_model_args") or [{}, {}]
    arch = cfg.get("arch_specifier", "no-align+fused-gelu-mlp")
    if "fused-gelu-mlp" not in arch:
        raise CheckpointError(f"config.json: arch_specifier {arch!r} is not the fused GELU projector")
    tc = dict(LLAMA2_7B)
    text = cfg.get("text_config") or {}
    if text.get("model_type", "llama") != "llama":
        raise CheckpointError(f"config.json: text_config.model_type {text['model_type']!r} is not llama")
    if text.get("rope_scaling"):
        raise CheckpointError(f"config.json: text_config.rope_scaling {text['rope_scaling']!r} is not supported")
    tc.update({k: v for k, v in text.items() if k in LLAMA2_7B and v is not None})
    rope = text.get("rope_parameters") or {}          # transformers >= 5 nests rope_theta here
    if rope.get("rope_type", "default") != "default":
        raise CheckpointError(f"config.json: text_config.rope_parameters {rope!r} is not plain RoPE")
    tc["rope_theta"] = rope.get("rope_theta", tc["rope_theta"])
    heads = int(tc["num_attention_heads"])
    if text.get("head_dim") not in (None, int(tc["hidden_size"]) // heads):
        raise CheckpointError(f"config.json: text_config.head_dim {text['head_dim']} != hidden_size / heads")
    vocab = int(tc["vocab_size"])

    c = ml_collections.ConfigDict(base.to_dict()) if base is not None else _default_base()
    c.image_size = int(sizes[0])
    c.dino = _vit_config(ids[0], overrides[0], sizes[0], acts[0])
    c.siglip = _vit_config(ids[1], overrides[1], sizes[1], acts[1])
    if num_patches(c.dino) != num_patches(c.siglip):
        raise CheckpointError(f"config.json: backbones give {num_patches(c.dino)} and {num_patches(c.siglip)} patches")
    c.llm = ml_collections.ConfigDict(dict(
        vocab_size=vocab, width=int(tc["hidden_size"]), depth=int(tc["num_hidden_layers"]), heads=heads,
        kv_heads=int(tc["num_key_value_heads"] or heads), mlp_dim=int(tc["intermediate_size"]),
        norm_eps=float(tc["rms_norm_eps"]), rope_theta=float(tc["rope_theta"]),
        pad_id=int(cfg.get("pad_token_id", text.get("pad_token_id", vocab - 1)))))
    c.projector_hidden = 4 * (c.dino.width + c.siglip.width)
    return c


# ------------------------------------------------------------------------------------------- tensor plan

class Slot(NamedTuple):
    """Where one checkpoint tensor goes: params[dest] (or params[dest][index] when layer-stacked)."""
    dest: tuple
    index: Optional[int]
    n: Optional[int]          # stack length, None when not stacked
    shape: tuple              # shape in the checkpoint (torch layout)
    perm: Optional[tuple]     # transpose from torch to Flax layout


_T = (1, 0)


def _vit_plan(prefix: str, name: str, c) -> dict:
    d, p, f = c.width, c.patch_size, c.mlp_dim
    plan = {
        prefix + "patch_embed.proj.weight": Slot((name, "patch_embed", "kernel"), None, None, (d, 3, p, p), (2, 3, 1, 0)),
        prefix + "patch_embed.proj.bias": Slot((name, "patch_embed", "bias"), None, None, (d,), None),
        prefix + "pos_embed": Slot((name, "pos_embed"), None, None, (1, num_patches(c), d), None),
        prefix + "norm.weight": Slot((name, "norm", "scale"), None, None, (d,), None),
        prefix + "norm.bias": Slot((name, "norm", "bias"), None, None, (d,), None),
    }
    if c.class_token:
        plan[prefix + "cls_token"] = Slot((name, "cls_token"), None, None, (1, 1, d), None)
    if c.num_registers:
        plan[prefix + "reg_token"] = Slot((name, "reg_token"), None, None, (1, c.num_registers, d), None)
    block = {"norm1.weight": ("norm1", "scale", (d,), None), "norm1.bias": ("norm1", "bias", (d,), None),
             "attn.qkv.weight": ("qkv", "kernel", (3 * d, d), _T), "attn.qkv.bias": ("qkv", "bias", (3 * d,), None),
             "attn.proj.weight": ("proj", "kernel", (d, d), _T), "attn.proj.bias": ("proj", "bias", (d,), None),
             "norm2.weight": ("norm2", "scale", (d,), None), "norm2.bias": ("norm2", "bias", (d,), None),
             "mlp.fc1.weight": ("fc1", "kernel", (f, d), _T), "mlp.fc1.bias": ("fc1", "bias", (f,), None),
             "mlp.fc2.weight": ("fc2", "kernel", (d, f), _T), "mlp.fc2.bias": ("fc2", "bias", (d,), None)}
    if c.layerscale:
        block["ls1.scale_factor"] = ("ls1", "scale", (d,), None)
        block["ls2.scale_factor"] = ("ls2", "scale", (d,), None)
    k = feature_depth(c)
    for i in range(c.depth):
        stack, j, n = ("blocks", i, k) if i < k else ("blocks_tail", i - k, c.depth - k)
        for key, (mod, leaf, shape, perm) in block.items():
            plan[f"{prefix}blocks.{i}.{key}"] = Slot((name, stack, "layers", mod, leaf), j, n, shape, perm)
    return plan


def _llm_plan(c) -> dict:
    d, f, v = c.width, c.mlp_dim, c.vocab_size
    hd = d // c.heads
    pre = "language_model.model."
    plan = {
        pre + "embed_tokens.weight": Slot(("llm", "embed_tokens", "embedding"), None, None, (v, d), None),
        pre + "norm.weight": Slot(("llm", "norm", "scale"), None, None, (d,), None),
        "language_model.lm_head.weight": Slot(("llm", "lm_head", "kernel"), None, None, (v, d), _T),
    }
    layer = {"self_attn.q_proj.weight": ("q_proj", "kernel", (c.heads * hd, d), _T),
             "self_attn.k_proj.weight": ("k_proj", "kernel", (c.kv_heads * hd, d), _T),
             "self_attn.v_proj.weight": ("v_proj", "kernel", (c.kv_heads * hd, d), _T),
             "self_attn.o_proj.weight": ("o_proj", "kernel", (d, c.heads * hd), _T),
             "mlp.gate_proj.weight": ("gate_proj", "kernel", (f, d), _T),
             "mlp.up_proj.weight": ("up_proj", "kernel", (f, d), _T),
             "mlp.down_proj.weight": ("down_proj", "kernel", (d, f), _T),
             "input_layernorm.weight": ("input_layernorm", "scale", (d,), None),
             "post_attention_layernorm.weight": ("post_attention_layernorm", "scale", (d,), None)}
    for i in range(c.depth):
        for key, (mod, leaf, shape, perm) in layer.items():
            plan[f"{pre}layers.{i}.{key}"] = Slot(("llm", "layers", "layers", mod, leaf), i, c.depth, shape, perm)
    return plan


def tensor_plan(vlm_config) -> dict:
    """Checkpoint tensor name -> Slot, for every tensor the model reads."""
    cv, d, h = vlm_config.dino.width + vlm_config.siglip.width, vlm_config.llm.width, vlm_config.projector_hidden
    plan = {**_vit_plan(DINO_PREFIX, "dino", vlm_config.dino), **_vit_plan(SIGLIP_PREFIX, "siglip", vlm_config.siglip)}
    for fc, (o, i) in {"fc1": (h, cv), "fc2": (d, h), "fc3": (d, d)}.items():
        plan[f"projector.{fc}.weight"] = Slot(("projector", fc, "kernel"), None, None, (o, i), _T)
        plan[f"projector.{fc}.bias"] = Slot(("projector", fc, "bias"), None, None, (o,), None)
    plan.update(_llm_plan(vlm_config.llm))
    return plan


def is_skipped(name: str) -> bool:
    return name.startswith(SKIPPED_PREFIXES) or name.endswith(SKIPPED_SUFFIXES)


# ------------------------------------------------------------------------------------------------ loading

def _shard_headers(path: str) -> dict:
    """Checkpoint tensor name -> (shard file path, TensorInfo), over all shards."""
    index = os.path.join(path, INDEX_FILE)
    if os.path.exists(index):
        with open(index) as f:
            weight_map = json.load(f).get("weight_map")
        if not isinstance(weight_map, dict):
            raise CheckpointError(f"{index}: no 'weight_map'")
        files = sorted(set(weight_map.values()))
    elif os.path.exists(os.path.join(path, SINGLE_FILE)):
        weight_map, files = None, [SINGLE_FILE]
    else:
        raise CheckpointError(f"{path}: neither {INDEX_FILE} nor {SINGLE_FILE} found")
    found = {}
    for fname in files:
        fpath = os.path.join(path, fname)
        if not os.path.exists(fpath):
            raise CheckpointError(f"{index}: shard {fname} is listed but missing")
        for name, info in safetensors_io.read_header(fpath).items():
            if name in found:
                raise CheckpointError(f"{path}: tensor {name!r} appears in {found[name][0]} and {fpath}")
            found[name] = (fpath, info)
    if weight_map is not None:
        for name, fname in weight_map.items():
            if name not in found or os.path.basename(found[name][0]) != fname:
                raise CheckpointError(f"{index}: tensor {name!r} is mapped to {fname} but is not in that shard")
    return found


def _check(plan: dict, found: dict, path: str) -> None:
    missing = sorted(k for k in plan if k not in found)
    unexpected = sorted(k for k in found if k not in plan and not is_skipped(k))
    misshaped = sorted(f"{k} {tuple(found[k][1].shape)} in {os.path.basename(found[k][0])} (expected {plan[k].shape})"
                       for k in plan if k in found and tuple(found[k][1].shape) != plan[k].shape)
    if missing or unexpected or misshaped:
        lines = [f"{path}: checkpoint does not match the model config"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                shown = items[:20] + ([f"... and {len(items) - 20} more"] if len(items) > 20 else [])
                lines.append(f"  {title} ({len(items)}): " + ", ".join(shown))
        raise CheckpointError("\n".join(lines))


def check_files(path: str, vlm_config) -> dict:
    """Read every shard's header and check the tensor list and shapes against `vlm_config`, reading no data.

    Returns the headers (name -> (file, TensorInfo)); raises CheckpointError naming each bad tensor and file."""
    found = _shard_headers(path)
    _check(tensor_plan(vlm_config), found, path)
    return found


def _set(tree: dict, dest: tuple, value) -> None:
    for k in dest[:-1]:
        tree = tree.setdefault(k, {})
    tree[dest[-1]] = value


def read_vlm_config(path: str, base: Optional[ml_collections.ConfigDict] = None) -> ml_collections.ConfigDict:
    """The `config.model.vlm` of an OpenVLA checkpoint dir (from its config.json), `checkpoint` set to `path`."""
    cfg_path = os.path.join(path, "config.json")
    if not os.path.exists(cfg_path):
        raise CheckpointError(f"{path}: no config.json")
    with open(cfg_path) as f:
        vlm_config = vlm_config_from_openvla(json.load(f), base)
    vlm_config.checkpoint = str(path)
    return vlm_config


def load_vlm(path: str, dtype=None, base: Optional[ml_collections.ConfigDict] = None):
    """OpenVLA HF checkpoint dir -> (vlm_config, params) with params a nested dict of numpy arrays
    (`{'dino', 'siglip', 'projector', 'llm'}`, layer-stacked when vlm_config.scan_layers).

    dtype: None keeps the stored dtype (bfloat16 for OpenVLA-7B: ~15 GB on the host instead of 30 GB
    of float32; cast on device), or e.g. np.float32. base: see `vlm_config_from_openvla`."""
    vlm_config = read_vlm_config(path, base)
    plan = tensor_plan(vlm_config)
    found = check_files(path, vlm_config)

    params: dict = {}
    arrays: dict = {}   # dest -> preallocated array
    by_file: dict = {}
    for name in plan:
        by_file.setdefault(found[name][0], []).append(name)
    for fpath, names in by_file.items():
        with safetensors_io.open_tensors(fpath) as get:
            for name in names:
                slot = plan[name]
                src = get(name)
                if slot.perm is not None:
                    src = src.transpose(slot.perm)
                if slot.dest not in arrays:
                    shape = src.shape if slot.n is None else (slot.n,) + src.shape
                    arrays[slot.dest] = np.empty(shape, np.dtype(dtype) if dtype is not None else src.dtype)
                    _set(params, slot.dest, arrays[slot.dest])
                if slot.index is None:
                    arrays[slot.dest][...] = src
                else:
                    arrays[slot.dest][slot.index] = src
                del src
    if not vlm_config.get("scan_layers", True):
        params = unstack_layers(params)
    return vlm_config, params

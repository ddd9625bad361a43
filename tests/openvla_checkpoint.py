"""Tiny checkpoints in OpenVLA's HF layout (config.json, sharded safetensors, tokenizer.model), written by tests.

The tensors are random, their names and layouts OpenVLA's (`openvla.tensor_plan`, proven against
timm/transformers state dicts in test_vlm_parity.py), and `config.json` is openvla/openvla-7b's with
the sizes shrunk through `timm_model_args` / `text_config`, so `train.py --config.model.vlm.checkpoint=DIR`
reads it exactly as it reads the real one.
"""

import json

import numpy as np

from geovla_jax.checkpoints import openvla

# openvla/openvla-7b's config.json (fields that bear on the architecture, verbatim; norm_stats dropped).
OPENVLA_7B_CONFIG = {
    "arch_specifier": "no-align+fused-gelu-mlp", "hf_llm_id": "meta-llama/Llama-2-7b-hf",
    "image_resize_strategy": "resize-naive", "image_sizes": [224, 224], "llm_backbone_id": "llama2-7b-pure",
    "llm_max_length": 2048, "model_type": "openvla", "n_action_bins": 256, "output_projector_states": False,
    "pad_to_multiple_of": 64, "pad_token_id": 32000,
    "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064},
    "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
    "timm_override_act_layers": [None, None], "torch_dtype": "bfloat16", "use_fused_vision_backbone": True,
    "vision_backbone_id": "dinosiglip-vit-so-224px",
}


def tiny_openvla_config(width=64, depth=2, mlp=128, vocab=320):
    return dict(OPENVLA_7B_CONFIG, image_sizes=[32, 32],
                timm_model_args=[dict(patch_size=8, embed_dim=32, depth=3, num_heads=2, mlp_ratio=2.0),
                                 dict(patch_size=8, embed_dim=48, depth=3, num_heads=2, mlp_ratio=2.0)],
                text_config=dict(model_type="llama", vocab_size=vocab, hidden_size=width, intermediate_size=mlp,
                                 num_hidden_layers=depth, num_attention_heads=4, num_key_value_heads=2))


def config_json_for(vlm) -> dict:
    """openvla-7b's config.json shrunk to describe the VLM of a GeoVLA config (`config.model.vlm`)."""
    def vit(c):
        return dict(patch_size=c.patch_size, embed_dim=c.width, depth=c.depth, num_heads=c.heads,
                    mlp_ratio=c.mlp_dim / c.width)
    llm = vlm.llm
    return dict(OPENVLA_7B_CONFIG, image_sizes=[vlm.image_size, vlm.image_size], pad_token_id=llm.pad_id,
                timm_model_args=[vit(vlm.dino), vit(vlm.siglip)],
                text_config=dict(model_type="llama", vocab_size=llm.vocab_size, hidden_size=llm.width,
                                 intermediate_size=llm.mlp_dim, num_hidden_layers=llm.depth, num_attention_heads=llm.heads,
                                 num_key_value_heads=llm.kv_heads, rms_norm_eps=llm.norm_eps,
                                 pad_token_id=llm.pad_id))


def write_checkpoint(path, cfg_json, shards=2, tamper=None, dtype=np.float32, seed=0):
    """Random tensors for every name the loader expects (+ SigLIP's unused head), split into `shards` files.

    Returns {name: array} as written (after `tamper`, a function that may edit the dict)."""
    from safetensors.numpy import save_file

    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(cfg_json))
    plan = openvla.tensor_plan(openvla.vlm_config_from_openvla(cfg_json))
    rng = np.random.default_rng(seed)
    tensors = {k: rng.standard_normal(s.shape, np.float32).astype(dtype) for k, s in plan.items()}
    siglip_width = plan["vision_backbone.fused_featurizer.pos_embed"].shape[-1]
    tensors["vision_backbone.fused_featurizer.attn_pool.latent"] = np.zeros((1, 1, siglip_width), dtype)
    if tamper:
        tamper(tensors)
    names = sorted(tensors)
    weight_map = {}
    for i in range(shards):
        fname = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: tensors[k] for k in names[i::shards]}
        save_file(part, str(path / fname))   # bf16 via ml_dtypes is written as BF16
        weight_map.update({k: fname for k in part})
    (path / openvla.INDEX_FILE).write_text(json.dumps({"weight_map": weight_map}))
    return tensors


def write_tokenizer(path, vocab_size=120):
    """A SentencePiece model trained like Llama-2's (bpe, unk 0 / bos 1 / eos 2, no pad piece), without byte
    fallback so that it fits below a tiny config's pad id."""
    import sentencepiece as spm

    corpus = path / "corpus.txt"
    words = ["open the drawer of the cabinet", "turn on the stove", "put the bowl on the plate",
             "pick up the black bowl and place it on the plate", "In: What action should the robot take to"]
    corpus.write_text("\n".join(words * 30))
    spm.SentencePieceTrainer.train(input=str(corpus), model_prefix=str(path / "tokenizer"), vocab_size=vocab_size,
                                   model_type="bpe", unk_id=0, bos_id=1, eos_id=2, pad_id=-1, byte_fallback=False,
                                   character_coverage=1.0, normalization_rule_name="identity",
                                   remove_extra_whitespaces=False, minloglevel=2)
    corpus.unlink()
    (path / "tokenizer.vocab").unlink()
    return path / "tokenizer.model"


def write_openvla_dir(path, vlm, seed=0, shards=2):
    """A whole OpenVLA-layout dir for a GeoVLA config's VLM: (tensors, path). Tokenizer ids stay below pad."""
    tensors = write_checkpoint(path, config_json_for(vlm), shards=shards, seed=seed)
    write_tokenizer(path, vocab_size=min(120, vlm.llm.pad_id))
    return tensors


def expected_vlm_leaves(tensors, vlm_config) -> dict:
    """{'dino/blocks/layers/qkv/kernel': array, ...}: what the VLM params subtree must hold after a load."""
    out: dict = {}
    for name, slot in openvla.tensor_plan(vlm_config).items():
        value = tensors[name] if slot.perm is None else tensors[name].transpose(slot.perm)
        key = "/".join(slot.dest)
        if slot.n is None:
            out[key] = value
        else:
            out.setdefault(key, [None] * slot.n)[slot.index] = value
    return {k: np.stack(v) if isinstance(v, list) else v for k, v in out.items()}

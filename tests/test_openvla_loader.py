"""openvla.load_vlm: OpenVLA config.json parsing, error reporting, layouts, dtypes and streaming memory.

Checkpoints here are written from numpy with the real `safetensors` writer; the key names themselves
are proven against timm/transformers state dicts in test_vlm_parity.py.
"""

import json
import tracemalloc

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from geovla_jax.configs import libero
from geovla_jax.models.prismatic import PrismaticVLM
from geovla_jax.checkpoints import openvla
from openvla_checkpoint import OPENVLA_7B_CONFIG, tiny_openvla_config, write_checkpoint


def _leaf(params, slot):
    node = params
    for k in slot.dest:
        node = node[k]
    return node if slot.index is None else node[slot.index]


def test_openvla_7b_config_json_gives_the_paper_architecture():
    got = openvla.vlm_config_from_openvla(OPENVLA_7B_CONFIG)
    want = libero.get_config("paper").model.vlm
    for part in ("dino", "siglip", "llm"):
        for field, value in want[part].items():
            assert got[part][field] == value, f"{part}.{field}: {got[part][field]} != {value}"
    assert got.projector_hidden == want.projector_hidden == 8704
    assert got.image_size == 224 and got.dino.act == got.siglip.act == "gelu"


@pytest.mark.parametrize("tamper, needle", [
    (lambda t: t.pop("language_model.model.layers.1.mlp.up_proj.weight"),
     "missing (1): language_model.model.layers.1.mlp.up_proj.weight"),
    (lambda t: t.__setitem__("projector.fc_2.weight", t.pop("projector.fc2.weight")),
     "unexpected (1): projector.fc_2.weight"),
    (lambda t: t.__setitem__("vision_backbone.featurizer.pos_embed", np.zeros((1, 17, 32), np.float32)),
     "mis-shaped (1): vision_backbone.featurizer.pos_embed (1, 17, 32) in model-0000"),
], ids=["missing", "misnamed", "misshaped"])
def test_bad_checkpoint_error_names_the_tensor(tmp_path, tamper, needle):
    write_checkpoint(tmp_path, tiny_openvla_config(), tamper=tamper)
    with pytest.raises(openvla.CheckpointError) as err:
        openvla.load_vlm(str(tmp_path))
    assert needle in str(err.value)
    if "fc_2" in needle:
        assert "missing (1): projector.fc2.weight" in str(err.value)


def test_unknown_backbone_id_without_sizes_is_rejected_by_name():
    cfg = dict(OPENVLA_7B_CONFIG, timm_model_ids=["vit_huge_patch14_clip_224", OPENVLA_7B_CONFIG["timm_model_ids"][1]])
    with pytest.raises(openvla.CheckpointError, match="vit_huge_patch14_clip_224"):
        openvla.vlm_config_from_openvla(cfg)


def test_index_pointing_at_the_wrong_shard_is_reported(tmp_path):
    write_checkpoint(tmp_path, tiny_openvla_config())
    index = json.loads((tmp_path / openvla.INDEX_FILE).read_text())
    key = "projector.fc1.bias"
    files = sorted(set(index["weight_map"].values()))
    index["weight_map"][key] = next(f for f in files if f != index["weight_map"][key])
    (tmp_path / openvla.INDEX_FILE).write_text(json.dumps(index))
    with pytest.raises(openvla.CheckpointError, match=key):
        openvla.load_vlm(str(tmp_path))


@pytest.mark.parametrize("stored, requested", [(ml_dtypes.bfloat16, None), (ml_dtypes.bfloat16, np.float32),
                                               (np.float32, None)])
def test_every_tensor_lands_transposed_in_its_slot_with_exact_values(tmp_path, stored, requested):
    tensors = write_checkpoint(tmp_path, tiny_openvla_config(), shards=3, dtype=stored)
    cfg, params = openvla.load_vlm(str(tmp_path), dtype=requested)
    for name, slot in openvla.tensor_plan(cfg).items():
        got = _leaf(params, slot)
        want = tensors[name] if slot.perm is None else tensors[name].transpose(slot.perm)
        assert got.dtype == np.dtype(requested or stored), name
        np.testing.assert_array_equal(got.astype(np.float32), want.astype(np.float32), err_msg=name)


@pytest.mark.parametrize("scan", [True, False])
def test_loaded_params_have_exactly_the_models_tree_and_shapes(tmp_path, scan):
    write_checkpoint(tmp_path, tiny_openvla_config())
    base = libero.get_config("tiny").model.vlm
    base.scan_layers = scan
    cfg, params = openvla.load_vlm(str(tmp_path), base=base)
    assert cfg.scan_layers is scan and cfg.max_text_len == base.max_text_len
    b, length = 1, 4
    abstract = jax.eval_shape(PrismaticVLM(cfg).init, jax.random.PRNGKey(0), jnp.zeros((b, 32, 32, 6)),
                              jnp.zeros((b, length), jnp.int32), jnp.ones((b, length), bool))["params"]
    want = jax.tree_util.tree_map(lambda a: a.shape, abstract)
    got = jax.tree_util.tree_map(lambda a: a.shape, params)
    assert got == want


def test_loading_streams_peak_host_memory_is_about_the_result_size(tmp_path):
    """A load-everything-then-stack loader would peak at ~2x the result; this one stays near 1x."""
    write_checkpoint(tmp_path, tiny_openvla_config(width=512, depth=4, mlp=1024, vocab=2048), shards=3)
    tracemalloc.start()
    try:
        _, params = openvla.load_vlm(str(tmp_path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    result = sum(a.nbytes for a in jax.tree_util.tree_leaves(params))
    assert result > 40e6
    assert peak < 1.1 * result, (peak, result)

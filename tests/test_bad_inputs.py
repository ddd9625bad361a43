"""The bad-input corpus: each case gets a clear error naming the culprit, or a documented safe handling.

Cases span data (depth, point maps, images, RLDS features, instructions, actions), configs (unknown
fields, meshes, batch sizes, variants, ablation names), checkpoints (missing, truncated, wrong
architecture) and policy inputs. "Safe handling" cases assert finite outputs and the mask they set.
"""

import glob
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax.configs import libero
from geovla_jax.shared import batch as batch_contract
from geovla_jax import checkpoints
from geovla_jax.shared import geometry, parallel
from geovla_jax.data import normalization, tokenizer
from geovla_jax.data.synthetic import synthetic_batch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def config():
    return libero.get_config("tiny")


# ------------------------------------------------------------------ data: depth and point maps

@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 0.0, -2.0, 1e6], ids=str)
def test_bad_depth_is_masked_never_nan(bad):
    depth = np.full((6, 6), 1.0, np.float32)
    depth[2, 3] = bad
    pts, valid = geometry.depth_to_points(depth, np.diag([5.0, 5.0, 1.0]).astype(np.float32),
                                          np.eye(4, dtype=np.float32), np.zeros(3, np.float32))
    assert not bool(valid[2, 3]) and int(valid.sum()) == 35
    assert bool(jnp.all(jnp.isfinite(pts)))


def test_all_invalid_point_map_passes_the_contract_and_is_all_masked(config):
    from geovla_jax.shared.transforms import model_inputs
    b = synthetic_batch(config, 2)
    b["depth"][:] = 0.0                    # no return anywhere
    batch_contract.check_batch(b, config)  # a legal batch: the PEN masks every token (tests/test_pen.py)
    inputs = model_inputs(b, config)
    assert not inputs["point_valid"].any() and not inputs["points"].any()


@pytest.mark.parametrize("key,change,match", [
    ("image", lambda x: x[:, :16], r"batch\['image'\] has shape"),
    ("depth", lambda x: x[..., :2], r"batch\['depth'\] has shape"),
    ("pixel_u", lambda x: x[:, :3], r"batch\['pixel_u'\] has shape"),
    ("input_ids", lambda x: x.astype(np.float32), r"batch\['input_ids'\] has dtype"),
    ("actions", lambda x: x[..., :6], r"batch\['actions'\] has shape"),
])
def test_malformed_batch_names_the_key(config, key, change, match):
    b = synthetic_batch(config, 2)
    b[key] = change(b[key])
    with pytest.raises(batch_contract.BatchError, match=match):
        batch_contract.check_batch(b, config)


def test_batch_missing_a_key_lists_what_it_has(config):
    b = synthetic_batch(config, 2)
    del b["ee_rot"]
    with pytest.raises(batch_contract.BatchError, match="missing 'ee_rot'.*has"):
        batch_contract.check_batch(b, config)


def test_action_dimension_mismatch_names_both_sizes():
    stats = {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7}, "gripper": {"open": -1.0, "close": 1.0}}
    with pytest.raises(ValueError, match="6 dims, statistics 7"):
        normalization.normalize_actions(np.zeros((3, 6), np.float32), stats)


def test_empty_instruction_still_gives_a_valid_prompt(config):
    tok = tokenizer.make_tokenizer(config.model.vlm)
    ids, mask = tok.encode_batch(["", "pick up the bowl"], config.model.vlm.max_text_len)
    ids, mask = np.asarray(ids), np.asarray(mask)
    assert ids[0, 0] == 1 and mask[0].sum() >= 2  # BOS + (empty prompt) + EOS, not an empty row
    assert mask[1].sum() > mask[0].sum()


@pytest.fixture(scope="module")
def toy_rlds(tmp_path_factory):
    from geovla_jax.data import rlds_writer
    from geovla_jax.data.toy_episodes import SIZE, make_episode
    root = tmp_path_factory.mktemp("rlds_bad")
    rlds_writer.write_rlds_dataset([make_episode(0, 4), make_episode(1, 5)], data_dir=root, name="toy",
                                   image_shape=(SIZE, SIZE, 3), depth_shape=(SIZE, SIZE))
    return str(root)


def _rlds_config(data_dir):
    c = libero.get_config("tiny")
    c.data.source, c.data.data_dir, c.data.datasets = "rlds", data_dir, (("toy", 1.0),)
    c.train.global_batch = 2
    return c


def test_missing_rlds_feature_is_named_with_what_the_dataset_has(toy_rlds):
    from geovla_jax.data import rlds, train_batches
    c = _rlds_config(toy_rlds)
    c.data.features.depth = "steps/observation/depth_typo"
    with pytest.raises(rlds.DatasetError, match=r"depth_typo.*"):
        next(train_batches.make_train_iterator(c, seed=0))


def test_missing_dataset_is_named_with_what_the_data_dir_has(toy_rlds):
    from geovla_jax.data import rlds, train_batches
    c = _rlds_config(toy_rlds)
    c.data.datasets = (("libero_nowhere", 1.0),)
    with pytest.raises(rlds.DatasetError, match="libero_nowhere.*toy"):
        next(train_batches.make_train_iterator(c, seed=0))


@pytest.mark.parametrize("datasets, match", [
    ((("toy", 1.0, "openvla2"),), r"dataset 'toy' asks for layout 'openvla2'; config.data.layouts has \['geovla', 'openvla'\]"),
    ((("toy", 1.0), ("toy", 2.0)), "names 'toy' twice"),
    ((("toy",),), r"entry \('toy',\) must be \(name, weight\) or \(name, weight, layout\)"),
])
def test_a_malformed_mixture_is_named_before_anything_runs(toy_rlds, datasets, match):
    from geovla_jax.training.loop import ConfigError, check_config
    c = _rlds_config(toy_rlds)
    c.data.datasets = datasets
    with pytest.raises(ConfigError, match=match):
        check_config(c)


def test_a_resume_onto_another_data_order_names_what_changed(toy_rlds):
    from geovla_jax.data import order_plan
    c = _rlds_config(toy_rlds)
    saved = order_plan.data_state(c, process_count=1)
    c.train.global_batch = 4
    with pytest.raises(order_plan.DataOrderError, match=r"global_batch: 2 -> 4.*allow_order_change"):
        order_plan.check_data_state(saved, order_plan.data_state(c, process_count=1))


def test_episode_with_wrong_image_size_is_refused_by_the_writer(tmp_path):
    from geovla_jax.data import rlds_writer
    from geovla_jax.data.toy_episodes import SIZE, make_episode
    ep = make_episode(0, 3)
    ep["steps"]["observation"]["image"] = ep["steps"]["observation"]["image"][:, :-1]
    with pytest.raises(rlds_writer.EpisodeFormatError, match="image"):
        rlds_writer.write_rlds_dataset([ep], data_dir=tmp_path, name="bad", image_shape=(SIZE, SIZE, 3),
                                       depth_shape=(SIZE, SIZE))


# ------------------------------------------------------------------ configs

def test_unknown_config_field_on_the_command_line_is_named():
    out = subprocess.run([sys.executable, "train.py", "--config=configs/libero.py:tiny", "--workdir=/tmp/unused",
                          "--config.train.learning_rate=1"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert out.returncode != 0
    assert "learning_rate" in out.stderr


def test_unknown_config_field_in_python_is_refused(config):
    c = libero.get_config("tiny")
    with pytest.raises(AttributeError, match="lerning_rate"):
        c.train.lerning_rate = 1.0


def test_unknown_variant_is_named():
    with pytest.raises(ValueError, match="'huge'"):
        libero.get_config("huge")


@pytest.mark.parametrize("data,fsdp,match", [(3, 1, "does not match the 1 available"), (-1, -1, "at most one")])
def test_mesh_that_does_not_fit_the_devices(data, fsdp, match):
    import ml_collections
    with pytest.raises(parallel.MeshError, match=match):
        parallel.make_mesh(ml_collections.ConfigDict(dict(data=data, fsdp=fsdp)))


def test_batch_not_divisible_by_devices_names_the_field():
    import ml_collections
    from jax.sharding import Mesh
    mesh = Mesh(np.array(jax.devices()[:1] * 1).reshape(1, 1), parallel.BATCH_AXES)
    parallel.check_batch_divisible(3, mesh)  # one device: anything divides
    fake = type("FakeMesh", (), {"devices": np.empty((2, 2))})()
    with pytest.raises(parallel.MeshError, match="train.global_batch=6"):
        parallel.check_batch_divisible(6, fake)
    del ml_collections


@pytest.mark.parametrize("field,value", [("pen.anchor", "centroid"), ("pen.pos_encoding", "sinusoid"),
                                         ("dit.routing", "sparse")])
def test_unknown_ablation_value_is_named(field, value):
    from geovla_jax.models.geovla import GeoVLA, init_params
    c = libero.get_config("tiny")
    section, name = field.split(".")
    setattr(c.model[section], name, value)
    from geovla_jax.shared.transforms import model_inputs
    b = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in model_inputs(synthetic_batch(c, 1), c).items()}
    with pytest.raises(ValueError, match=value):
        jax.eval_shape(lambda r, b: init_params(GeoVLA(c.model), c, r, b), jax.random.PRNGKey(0), b)


# ------------------------------------------------------------------ checkpoints

@pytest.fixture(scope="module")
def saved_checkpoint(tmp_path_factory, config):
    from geovla_jax.models.geovla import GeoVLA
    from geovla_jax.training.state import create_train_state
    from geovla_jax.data.synthetic import synthetic_statistics
    workdir = tmp_path_factory.mktemp("ckpt")
    b = {k: jnp.asarray(v) for k, v in synthetic_batch(config, 1).items()}
    state = jax.jit(lambda r: create_train_state(config, GeoVLA(config.model), b, r))(jax.random.PRNGKey(0))
    ck = checkpoints.Checkpointer(str(workdir), config)
    ck.save(1, state, synthetic_statistics(config), force=True)
    ck.close()
    return workdir


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_missing_checkpoint_directory_is_named(tmp_path):
    with pytest.raises(checkpoints.CheckpointError, match="nowhere"):
        checkpoints.load_for_inference(str(tmp_path / "nowhere"))


def test_workdir_without_a_complete_checkpoint(tmp_path):
    (tmp_path / "checkpoints" / "7.orbax-checkpoint-tmp-123").mkdir(parents=True)  # an interrupted save
    with pytest.raises(checkpoints.CheckpointError, match="no complete checkpoint"):
        checkpoints.load_for_inference(str(tmp_path))


def test_truncated_checkpoint_file_gives_a_clear_error(saved_checkpoint, tmp_path):
    from geovla_jax.serving.policy import GeoVLAPolicy
    work = _copy(saved_checkpoint, tmp_path / "trunc")
    files = [f for f in glob.glob(str(work / "checkpoints" / "1" / "state" / "**" / "*"), recursive=True)
             if os.path.isfile(f) and os.path.getsize(f) > 1000]
    assert files
    for f in files:
        with open(f, "r+b") as fh:
            fh.truncate(os.path.getsize(f) // 2)
    with pytest.raises(checkpoints.CheckpointError, match="checkpoint step 1 in .*trunc"):
        GeoVLAPolicy.load(str(work))


def test_checkpoint_with_missing_state_files(saved_checkpoint, tmp_path):
    import shutil
    from geovla_jax.serving.policy import GeoVLAPolicy
    work = _copy(saved_checkpoint, tmp_path / "missing")
    shutil.rmtree(work / "checkpoints" / "1" / "state")
    with pytest.raises(checkpoints.CheckpointError, match="missing"):
        GeoVLAPolicy.load(str(work))


def test_checkpoint_of_another_architecture_is_refused(saved_checkpoint, tmp_path):
    from geovla_jax.checkpoints.orbax_store import restore_params
    config, _, manager, step = checkpoints.load_for_inference(str(saved_checkpoint))
    other = libero.get_config("tiny")
    other.model.dit.width = 48  # a different action expert
    try:
        with pytest.raises(checkpoints.CheckpointError, match=r"(?i)do not fit|shape"):
            restore_params(manager, step, other)
    finally:
        manager.close()


# ------------------------------------------------------------------ policy inputs

def _obs(b=2, size=32):
    return {"image": np.zeros((b, size, size, 3), np.uint8), "depth": np.ones((b, size, size), np.float32),
            "camera_intrinsics": np.tile(np.eye(3, dtype=np.float32), (b, 1, 1)),
            "camera_extrinsics": np.tile(np.eye(4, dtype=np.float32), (b, 1, 1)),
            "state": np.zeros((b, 8), np.float32), "instruction": ["open the drawer"] * b}


@pytest.mark.parametrize("edit,match", [
    (lambda o: o.pop("depth"), r"missing \['depth'\]"),
    (lambda o: o.update(image=o["image"].astype(np.float32)), "must be uint8"),
    (lambda o: o.update(depth=o["depth"][0]), r"observation\['depth'\]"),
    (lambda o: o.update(camera_intrinsics=np.zeros((2, 4, 4))), r"camera_intrinsics"),
    (lambda o: o.update(instruction=["a", "b", "c"]), "3 strings for B=2"),
    (lambda o: o["state"].__setitem__((0, 0), np.nan), r"state'\] has non-finite"),
])
def test_bad_policy_observation_is_named(config, edit, match):
    from geovla_jax.serving.observation import ObservationError, validate_observation
    obs = _obs()
    edit(obs)
    with pytest.raises(ObservationError, match=match):
        validate_observation(obs, config)


# ------------------------------------------------------------------ no pickle anywhere

def test_no_pickle_in_the_code_base():
    offenders = []
    for path in glob.glob(os.path.join(ROOT, "**", "*.py"), recursive=True):
        if "/tests/" in path or "/.whl/" in path or "site-packages" in path:
            continue
        text = open(path, encoding="utf-8").read()
        if re.search(r"^\s*(import|from)\s+(c?pickle|dill|joblib)\b|allow_pickle\s*=\s*True|torch\.load\(", text, re.M):
            offenders.append(os.path.relpath(path, ROOT))
    assert not offenders, f"pickle-based (de)serialisation in {offenders}"

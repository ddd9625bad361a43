"""Checkpoint integrity at load: `GeoVLAPolicy.load` and resume check what they read, name the file at
fault, fall back past a damaged or half-written newest step (saying so), and never load part of a step."""

import glob
import json
import logging
import os
import shutil

import jax
import jax.numpy as jnp
import pytest

from geovla_jax import checkpoints
from geovla_jax.checkpoints import integrity
from geovla_jax.serving.policy import GeoVLAPolicy


@pytest.fixture(scope="module")
def config(tiny_config):
    return tiny_config


@pytest.fixture(scope="module")
def state(tiny_config, tiny_model):
    """A train state of the session's tiny params (no compile of its own)."""
    from geovla_jax.training.optimizer import make_optimizer
    from geovla_jax.training.state import TrainState
    params = tiny_model[1]
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero + 1, params=params, opt_state=make_optimizer(tiny_config, params).init(params),
                      rng=jax.random.PRNGKey(0), nonfinite_steps=zero, nonfinite_total=zero)


@pytest.fixture(scope="module")
def two_steps(tmp_path_factory, config, state):
    """A work dir with complete steps 1 and 2 (the same state)."""
    from geovla_jax.data.synthetic import synthetic_statistics
    workdir = tmp_path_factory.mktemp("two_steps")
    ckpt = checkpoints.Checkpointer(str(workdir), config)
    for step in (1, 2):
        ckpt.save(step, state, synthetic_statistics(config), force=True)
    ckpt.close()
    return workdir


@pytest.fixture
def work(two_steps, tmp_path):
    return shutil.copytree(two_steps, tmp_path / "work")


def _largest_array_file(step_dir):
    files = [f for f in glob.glob(os.path.join(step_dir, "state", "**", "*"), recursive=True)
             if os.path.isfile(f) and "/d/" in f]
    return max(files, key=os.path.getsize)


def _truncate(path):
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)


def test_every_step_lists_its_files_and_sizes_inside_the_atomic_save(two_steps):
    step_dir = two_steps / "checkpoints" / "2"
    listed = json.loads((step_dir / integrity.MANIFEST).read_text())["files"]
    found = integrity.file_sizes(step_dir)     # + orbax's top-level commit marker, written after the list
    assert {k: found[k] for k in listed} == listed and "stats/metadata" in listed and "assets/metadata" in listed
    assert any(name.startswith("state/") and "/d/" in name for name in listed)
    assert integrity.problems(step_dir) == []


def test_a_truncated_array_file_is_named_and_an_explicit_step_is_refused(work, config):
    bad = _largest_array_file(work / "checkpoints" / "2")
    _truncate(bad)
    with pytest.raises(checkpoints.CheckpointError, match=rf"step 2 .*{os.path.basename(bad)} is \d+ bytes, \d+ when written"):
        GeoVLAPolicy.load(str(work), step=2)
    ckpt = checkpoints.Checkpointer(str(work), config)
    try:
        with pytest.raises(checkpoints.CheckpointError, match=os.path.basename(bad)):
            ckpt.restore(None, step=2)        # resume checks the files before reading any
    finally:
        ckpt.close()


def test_a_damaged_newest_step_falls_back_to_the_last_complete_one_and_says_so(work, config, caplog):
    bad = _largest_array_file(work / "checkpoints" / "2")
    _truncate(bad)
    with caplog.at_level(logging.WARNING):
        _, _, manager, step = checkpoints.load_for_inference(str(work))     # what GeoVLAPolicy.load reads
        manager.close()
    assert step == 1 and "checkpoint step 2" in caplog.text and "falling back to step 1" in caplog.text
    assert os.path.basename(bad) in caplog.text
    # resuming: the same fallback, and the damaged step moved aside so that step 2 can be saved again
    ckpt = checkpoints.Checkpointer(str(work), config)
    try:
        assert ckpt.latest_step() == 1
        assert ckpt.manager.all_steps() == [1]
    finally:
        ckpt.close()
    assert sorted(os.listdir(work / "checkpoints")) == ["1", "2.incomplete"]


def test_a_half_written_step_left_by_a_crash_is_passed_over_and_named(work, caplog):
    leftover = work / "checkpoints" / f"3{integrity.TMP_MARK}"
    shutil.copytree(work / "checkpoints" / "2", leftover)       # what a SIGKILL mid-save leaves
    _truncate(_largest_array_file(leftover))
    with caplog.at_level(logging.WARNING):
        config, _, manager, step = checkpoints.load_for_inference(str(work))
        manager.close()
    assert step == 2 and str(leftover) in caplog.text and "interrupted" in caplog.text


@pytest.mark.parametrize("item", ["stats", "assets", "config"])
def test_a_missing_statistics_assets_or_config_file_is_named(work, item):
    os.remove(work / "checkpoints" / "2" / item / "metadata")
    with pytest.raises(checkpoints.CheckpointError, match=rf"checkpoints/2/{item}/metadata is missing"):
        GeoVLAPolicy.load(str(work), step=2)


@pytest.fixture(scope="module")
def saved_variants(tmp_path_factory, config, state):
    """Steps saved with what a damaged run could hold beside the same params: 1, a VLM directory that is
    gone and no stored tokenizer; 2, a corrupt tokenizer asset; 3, a config of a wider action expert."""
    from geovla_jax.data.synthetic import synthetic_statistics
    workdir = tmp_path_factory.mktemp("variants")
    gone, wider = config.copy_and_resolve_references(), config.copy_and_resolve_references()
    gone.model.vlm.checkpoint = str(workdir / "openvla-7b-deleted")
    wider.model.dit.width = 48               # the saved config says 48, the saved params are 32 wide
    corrupt = {checkpoints.TOKENIZER_ASSET: {"base64": "AAAA", "sha256": "0" * 64, "source": "tokenizer.model"}}
    ckpt = checkpoints.Checkpointer(str(workdir), config)
    for step, (cfg, assets) in enumerate([(gone, {}), (config, corrupt), (wider, {})], 1):
        ckpt.config, ckpt.assets = cfg, assets
        ckpt.save(step, state, synthetic_statistics(config), force=True)
    ckpt.close()
    return workdir


def test_a_step_without_a_tokenizer_whose_vlm_directory_is_gone_is_refused(saved_variants):
    """A run fine-tuned from OpenVLA tokenizes with its SentencePiece model: never fall back to bytes."""
    with pytest.raises(checkpoints.CheckpointError, match=r"checkpoints/1 stores no tokenizer .*openvla-7b-deleted"):
        GeoVLAPolicy.load(str(saved_variants), step=1)


def test_a_corrupt_tokenizer_asset_is_named(saved_variants):
    with pytest.raises(checkpoints.CheckpointError, match=r"checkpoints/2/assets/tokenizer.model is corrupt"):
        GeoVLAPolicy.load(str(saved_variants), step=2)


def test_a_config_that_does_not_fit_the_saved_params_names_both_files_and_shapes(saved_variants):
    with pytest.raises(checkpoints.CheckpointError,
                       match=r"params saved in .*checkpoints/3/state do not fit the model of the config "
                             r"\(.*checkpoints/3/config.*\d+ differ in shape, e.g. params/.*saved \(\d+"):
        GeoVLAPolicy.load(str(saved_variants), step=3)


def test_resume_refuses_a_state_of_another_shape_naming_the_params(two_steps, config, state):
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    kernel = abstract.params["params"]["action_expert"]["head"]["kernel"]
    abstract.params["params"]["action_expert"]["head"]["kernel"] = jax.ShapeDtypeStruct(
        (kernel.shape[0] + 16,) + kernel.shape[1:], kernel.dtype)          # a wider expert's head
    ckpt = checkpoints.Checkpointer(str(two_steps), config)
    try:
        with pytest.raises(checkpoints.CheckpointError,
                           match=r"1 differ in shape, e.g. params/params/action_expert/head/kernel: saved \(\d+"):
            ckpt.restore(abstract)
    finally:
        ckpt.close()


def test_a_truncated_step_of_an_older_version_without_a_file_list_is_still_never_a_partial_load(work):
    step_dir = work / "checkpoints" / "2"
    os.remove(step_dir / integrity.MANIFEST)
    _truncate(_largest_array_file(step_dir))
    with pytest.raises(checkpoints.CheckpointError, match=r"checkpoint step 2 in .*cannot be restored"):
        GeoVLAPolicy.load(str(work), step=2)

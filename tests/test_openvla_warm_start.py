"""The paper's recipe end to end on a tiny OpenVLA-layout checkpoint: weights into the train state, frozen parts,
resume over OpenVLA, a self-contained GeoVLA checkpoint, and FSDP placement on 8 devices.

The checkpoint (tests/openvla_checkpoint.py) describes exactly the VLM of tests/tiny_slim.py, so the train
step compiled here is the one every slim-config test shares through the persistent XLA cache.
"""

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geovla_jax import checkpoints
from geovla_jax.training import loop
from geovla_jax.shared.errors import CheckpointError
from geovla_jax.checkpoints import openvla
from openvla_checkpoint import expected_vlm_leaves, write_openvla_dir
from tiny_slim import cli_flags, fake_devices_flags, slim_tiny_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _config(checkpoint, steps, global_batch=16, freeze_vision=False):
    config = slim_tiny_config()
    config.model.vlm.checkpoint = str(checkpoint)
    config.model.vlm.freeze_vision = freeze_vision
    config.train.steps = steps
    config.train.global_batch = global_batch
    config.train.log_every = 1
    config.train.ckpt_every = 1000
    return config


def _saved_params(workdir, step=None):
    config, _, manager, step = checkpoints.load_for_inference(str(workdir), step)
    try:
        params = checkpoints.restore_params(manager, step, config)
    finally:
        manager.close()
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    return step, config, {"/".join(str(k.key) for k in p): np.asarray(v) for p, v in flat}


def _vlm(flat):
    return {k[len("params/vlm/"):]: v for k, v in flat.items() if k.startswith("params/vlm/")}


def _observation(config, b=2, seed=0):
    from geovla_jax.shared import geometry
    rng = np.random.default_rng(seed)
    size = config.model.vlm.image_size
    cam = np.asarray(geometry.look_at((0.0, -0.8, 0.9), (0.0, 0.0, 0.0)))
    return {"image": rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8),
            "depth": rng.uniform(0.5, 1.5, (b, size, size)).astype(np.float32),
            "camera_intrinsics": np.broadcast_to(np.asarray(geometry.intrinsics_from_fov(size, size, 60.0)),
                                                 (b, 3, 3)).copy(),
            "camera_extrinsics": np.broadcast_to(cam, (b, 4, 4)).copy(),
            "state": rng.uniform(-0.2, 0.2, (b, 8)).astype(np.float32),
            "instruction": ["open the drawer of the cabinet", "turn on the stove"][:b]}


@pytest.fixture(scope="module")
def openvla_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("openvla") / "openvla-tiny"
    tensors = write_openvla_dir(path, slim_tiny_config().model.vlm)
    return path, tensors


@pytest.mark.slow
def test_finetune_starts_from_the_checkpoint_freezes_resumes_over_it_and_serves_alone(openvla_dir, tmp_path):
    """One user path: warm start (step 0 = the file's tensors, PEN/3DAE fresh), delete the OpenVLA dir,
    resume to step 2 with frozen vision (the GeoVLA checkpoint wins), then act from the GeoVLA checkpoint alone."""
    src, tensors = openvla_dir
    dir_ = tmp_path / "openvla-copy"
    shutil.copytree(src, dir_)
    work, scratch = tmp_path / "work", tmp_path / "scratch"
    want = expected_vlm_leaves(tensors, openvla.read_vlm_config(str(dir_)))

    frozen = lambda checkpoint, steps: _config(checkpoint, steps, global_batch=4, freeze_vision=True)  # noqa: E731
    loop.train(frozen(dir_, 0), str(work), progress=False)
    step, saved_config, start = _saved_params(work)
    assert step == 0
    got = _vlm(start)
    assert sorted(got) == sorted(want)
    for k, v in want.items():
        np.testing.assert_array_equal(got[k], v.astype(np.float32), err_msg=k)
    # The rest is the same fresh init a run without the checkpoint gets (same seed).
    loop.train(frozen("none", 0), str(scratch), progress=False)
    _, _, fresh = _saved_params(scratch)
    others = [k for k in fresh if not k.startswith("params/vlm/")]
    assert others and all(np.array_equal(fresh[k], start[k]) for k in others)
    assert not np.array_equal(fresh["params/vlm/llm/embed_tokens/embedding"], start["params/vlm/llm/embed_tokens/embedding"])
    assert saved_config.model.vlm.dino.timm_id == "vit_large_patch14_reg4_dinov2.lvd142m"   # from config.json

    shutil.rmtree(dir_)   # resuming and serving need nothing from it
    config = frozen(dir_, 2)
    loop.train(config, str(work), progress=False)
    step, _, after = _saved_params(work)
    assert step == 2
    for k in after:
        if k.startswith(("params/vlm/dino/", "params/vlm/siglip/")):
            np.testing.assert_array_equal(after[k], start[k], err_msg=k)      # frozen: still the file's tensors
    for k in ("params/vlm/llm/embed_tokens/embedding", "params/vlm/projector/fc1/kernel"):
        assert not np.array_equal(after[k], start[k]), k                    # trained from them

    from geovla_jax.data import tokenizer
    from geovla_jax.serving.policy import GeoVLAPolicy
    policy = GeoVLAPolicy.load(str(work))
    original = tokenizer.make_tokenizer(str(src / "tokenizer.model"), prompt_template=config.data.prompt_template)
    obs = _observation(policy.config)
    for text in obs["instruction"]:   # the stored SentencePiece model, not a byte fallback
        assert policy.tokenizer.encode_instruction(text) == original.encode_instruction(text)
    actions = policy.act(obs)
    assert actions.shape == (2, 16, 7) and np.isfinite(actions).all()


def test_a_tensor_of_the_wrong_shape_fails_before_anything_compiles_naming_tensor_file_and_shapes(
        openvla_dir, tmp_path):
    src, _ = openvla_dir
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    index = __import__("json").loads((bad / openvla.INDEX_FILE).read_text())
    name = "language_model.model.layers.0.mlp.up_proj.weight"
    fname = index["weight_map"][name]
    from safetensors.numpy import load_file, save_file
    part = load_file(str(bad / fname))
    part[name] = np.zeros((127, 64), np.float32)
    save_file(part, str(bad / fname))
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, *_args, **_kw: compiles.append(event) if event.startswith("/jax/core/compile") else None)
    with pytest.raises(CheckpointError) as err:
        loop.train(_config(bad, steps=1), str(tmp_path / "w"), progress=False)
    message = str(err.value)
    assert name in message and fname in message and "(127, 64)" in message and "(128, 64)" in message
    assert compiles == []


@pytest.mark.slow
def test_eight_device_fsdp_run_places_every_shard_from_the_file_then_finetunes(openvla_dir, tmp_path):
    """train.py on 8 fake CPU devices, every VLM param sharded (fsdp_min_bytes=1): the step-0 state, gathered
    from the 8 devices' shards, is the file's tensors; the resumed run then trains."""
    src, tensors = openvla_dir
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=fake_devices_flags(8),
               PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))
    work = tmp_path / "fsdp8"
    base = [sys.executable, "train.py", "--config=configs/libero.py:tiny", *cli_flags(), f"--workdir={work}",
            f"--config.model.vlm.checkpoint={src}", "--config.train.fsdp_min_bytes=1", "--config.train.mesh.fsdp=8",
            "--config.train.global_batch=8", "--config.train.ckpt_every=1000"]
    for steps in (0, 2):
        proc = subprocess.run(base + [f"--config.train.steps={steps}"], cwd=ROOT, env=env, capture_output=True,
                              text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        if steps == 0:
            step, _, start = _saved_params(work)
            assert step == 0
            for k, v in expected_vlm_leaves(tensors, openvla.read_vlm_config(str(src))).items():
                np.testing.assert_array_equal(start[f"params/vlm/{k}"], v.astype(np.float32), err_msg=k)
    step, _, after = _saved_params(work)
    assert step == 2
    assert not np.array_equal(after["params/vlm/llm/embed_tokens/embedding"], start["params/vlm/llm/embed_tokens/embedding"])


def test_the_sharded_loader_gives_each_device_exactly_its_slice(openvla_dir):
    """In process on this host's devices: every addressable shard equals the slice of the file's tensor its
    index names (on one CPU device the slice is the whole tensor; the 8-device run above covers real shards)."""
    from geovla_jax.shared import parallel
    from geovla_jax.training.trainer import Trainer
    from geovla_jax.checkpoints import sharded
    src, tensors = openvla_dir
    config = _config(src, steps=0, global_batch=4)
    vlm = openvla.read_vlm_config(str(src))
    trainer = Trainer(config, parallel.make_mesh(config.train.mesh))
    loaded = sharded.load_sharded(str(src), vlm, trainer.abstract_vlm, trainer.state_sharding.params["params"]["vlm"])
    want = expected_vlm_leaves(tensors, vlm)
    flat = jax.tree_util.tree_flatten_with_path(loaded)[0]
    assert len(flat) == len(want)
    for path, array in flat:
        key = "/".join(str(k.key) for k in path)
        for shard in array.addressable_shards:
            np.testing.assert_array_equal(np.asarray(shard.data), want[key][shard.index].astype(np.float32),
                                          err_msg=key)
        assert array.dtype == jnp.float32 and array.sharding == sharded._node(
            trainer.state_sharding.params["params"]["vlm"], tuple(str(k.key) for k in path))

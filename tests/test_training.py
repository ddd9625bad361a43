"""Training: FSDP equals single-device, multi-process equals single-process, resume equals uninterrupted."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from tiny_slim import fake_devices_flags, slim_tiny_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "workers", "sharded_steps.py")


def _env(devices):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=fake_devices_flags(devices),
               PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))
    return env


def _run(out, runs, devices, **extra):
    cmd = [sys.executable, WORKER, f"--out={out}", f"--runs={runs}"] + [f"--{k}={v}" for k, v in extra.items()]
    return subprocess.Popen(cmd, env=_env(devices), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(*procs):
    for p in procs:
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 0, out[-4000:]


def _load(path):
    data = np.load(path + ".npz")
    with open(path + ".json") as f:
        meta = json.load(f)
    return data, meta


def _assert_same(a, b, atol=1e-5):
    np.testing.assert_allclose(a["losses"], b["losses"], atol=atol, rtol=0)
    keys = [k for k in a.files if k.startswith("p:")]
    assert keys == [k for k in b.files if k.startswith("p:")]
    worst = max(float(np.abs(a[k] - b[k]).max()) for k in keys)
    assert worst <= atol, f"params differ by {worst}"


@pytest.fixture(scope="module")
def one_process_runs(tmp_path_factory):
    """Single-process runs on 8 devices (2 data x 4 fsdp) and on 1 device, side by side (each compile is
    mostly one thread)."""
    out = tmp_path_factory.mktemp("one_process")
    runs = {"fsdp8": "8:2,4", "single": "1:1,1"}
    procs = []
    for name, run in runs.items():
        (out / name).mkdir()
        procs.append(_run(out / name, run, 8))
    _wait(*procs)
    return out


@pytest.mark.slow
def test_fsdp_on_8_devices_matches_one_device(one_process_runs):
    sharded, meta = _load(str(one_process_runs / "fsdp8" / "run0"))
    single, _ = _load(str(one_process_runs / "single" / "run0"))
    assert meta["devices"] == 8
    _assert_same(sharded, single)
    assert sharded["losses"][1] != sharded["losses"][0]  # the params really changed between steps


@pytest.mark.slow   # the multi-device runs' fixture
def test_parameters_of_at_least_4_mib_are_sharded_and_small_ones_replicated(one_process_runs):
    _, meta = _load(str(one_process_runs / "fsdp8" / "run0"))
    big = {k: s for k, s in meta["specs"].items() if meta["nbytes"][k] >= 4 * 2**20}
    assert big, "the test config must have at least one parameter of 4 MiB"
    assert all("fsdp" in s for s in big.values()), big
    small = [s for k, s in meta["specs"].items() if meta["nbytes"][k] < 4 * 2**20]
    assert small and not any("fsdp" in s for s in small)


@pytest.mark.slow
def test_two_processes_of_two_devices_match_one_device(one_process_runs, tmp_path):
    """Process 1 starts 35 s late: past the CPU collectives' 30 s patience, so the Trainer's
    compile-then-barrier is what keeps the first all-gather from failing (as it did in CI)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [_run(tmp_path, "0:1,4", 2, process_id=i, num_processes=2, port=port, stagger_s=35)
             for i in range(2)]
    _wait(*procs)
    multi, meta = _load(str(tmp_path / "run0"))
    single, _ = _load(str(one_process_runs / "single" / "run0"))
    assert meta["devices"] == 4
    _assert_same(multi, single)


def _tiny(steps):
    config = slim_tiny_config()
    config.train.steps = steps
    config.train.ckpt_every = 2
    config.train.log_every = 1
    return config


def _params(state):
    return {"/".join(str(getattr(k, "key", k)) for k in p): np.asarray(v)
            for p, v in jax.tree_util.tree_flatten_with_path(jax.device_get(state.params))[0]}


def _with_wandb_offline(config):
    config.log.wandb, config.log.wandb_mode = "geovla-tests", "offline"
    return config


def _tensorboard_scalars(workdir) -> dict:
    import glob

    import tensorflow as tf
    out = {}
    for path in sorted(glob.glob(os.path.join(workdir, "tensorboard", "events.*"))):
        for event in tf.compat.v1.train.summary_iterator(path):
            for value in event.summary.value:
                out.setdefault(value.tag, []).append(event.step)
    return out


@pytest.mark.slow
def test_stopping_and_resuming_gives_identical_params_and_one_continuous_log(tmp_path):
    """The resumed run's weights equal an uninterrupted run's, and its logs continue the first run's:
    metrics.jsonl, TensorBoard and the same W&B run (offline mode, written under the workdir)."""
    import glob

    from geovla_jax.training import loop
    straight, _ = loop.train(_tiny(5), str(tmp_path / "a"), progress=False)
    first, m1 = loop.train(_with_wandb_offline(_tiny(3)), str(tmp_path / "b"), progress=False)
    assert m1["step"] == 3
    resumed, m2 = loop.train(_with_wandb_offline(_tiny(5)), str(tmp_path / "b"), progress=False)
    assert m2["step"] == 5
    with open(tmp_path / "b" / "metrics.jsonl") as f:
        rows = [json.loads(line) for line in f]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    assert all(np.isfinite(r["train/loss"]) and r["train/steps_per_s"] > 0 for r in rows)
    assert "train/lr" not in rows[0]            # constant lr: in the config, not in the logs
    assert _tensorboard_scalars(tmp_path / "b")["train/loss"] == [1, 2, 3, 4, 5]
    run_id = (tmp_path / "b" / "wandb_run_id").read_text().strip()
    runs = sorted(glob.glob(str(tmp_path / "b" / "wandb" / "offline-run-*")))
    assert len(runs) == 2 and all(r.endswith(run_id) for r in runs)      # one W&B run, resumed
    logged = open(glob.glob(os.path.join(runs[-1], "*.wandb"))[0], "rb").read()
    assert b"train/loss" in logged and b"train/grad_norm" in logged
    assert not os.path.exists(tmp_path / "a" / "wandb")                 # off unless a project is named
    a, b = _params(straight), _params(resumed)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # and the run really trained between the stop and the end
    assert any(float(np.abs(_params(first)[k] - b[k]).max()) > 0 for k in a)
    assert "5" in os.listdir(tmp_path / "b" / "checkpoints")


@pytest.mark.slow
def test_resuming_at_step_5000_reads_the_data_from_step_5000_only(tmp_path):
    """The loop positions its data source at the resumed step instead of replaying what was consumed."""
    import itertools

    from geovla_jax import checkpoints
    from geovla_jax.shared import parallel
    from geovla_jax.training import loop
    from geovla_jax.data.synthetic import synthetic_batch, synthetic_statistics
    from geovla_jax.training.trainer import Trainer
    config = _tiny(5002)
    batch = lambda step: synthetic_batch(config, config.train.global_batch, seed=step)  # noqa: E731
    trainer = Trainer(config, parallel.make_mesh(config.train.mesh))
    state = trainer.init_state(0)
    state = state.replace(step=jax.device_put(np.int32(5000), state.step.sharding))
    ckpt = checkpoints.Checkpointer(str(tmp_path), config)
    ckpt.save(5000, state, synthetic_statistics(config), force=True)
    ckpt.close()
    starts, drawn = [], []

    def source(start):
        starts.append(start)
        for step in itertools.count(start):
            drawn.append(step)
            yield batch(step)

    final, last = loop.train(config, str(tmp_path), data=(source, synthetic_statistics(config)), progress=False)
    assert starts == [5000] and drawn == [5000, 5001]
    assert last["step"] == 5002 and int(final.step) == 5002
    with pytest.raises(loop.ConfigError, match="needs a function start_step"):
        loop.train(_tiny(5003), str(tmp_path), data=(iter([batch(0)]), synthetic_statistics(config)), progress=False)


@pytest.mark.slow
def test_in_training_evaluation_runs_the_suite_and_logs_its_success(tmp_path):
    from geovla_jax.training import loop
    config = _tiny(2)
    config.train.eval_every, config.train.eval_episodes = 2, 1
    config.eval.max_steps, config.eval.batch_size = 2, 10
    loop.train(config, str(tmp_path), progress=False)
    with open(tmp_path / "metrics.jsonl") as f:
        lines = [json.loads(line) for line in f]
    evals = [line for line in lines if "eval/success_rate" in line]
    assert [e["step"] for e in evals] == [2]
    assert evals[0]["eval/episodes"] == 10 and 0.0 <= evals[0]["eval/success_rate"] <= 1.0   # 10 tasks x 1


def test_paper_config_fails_fast_naming_the_fields_to_set(tmp_path):
    from geovla_jax.training import loop
    from geovla_jax.configs import libero
    config = libero.get_config("paper")
    with pytest.raises(loop.ConfigError, match="config.model.vlm.checkpoint"):
        loop.check_config(config)
    config.model.vlm.checkpoint = "none"
    with pytest.raises(loop.ConfigError, match="config.data.data_dir"):
        loop.check_config(config)
    config.data.data_dir = str(tmp_path / "missing")
    with pytest.raises(loop.ConfigError, match="does not exist"):
        loop.check_config(config)


@pytest.mark.slow
def test_frozen_vision_and_llm_stay_fixed_while_the_rest_trains():
    from geovla_jax.shared import parallel
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.training.trainer import Trainer
    config = slim_tiny_config()
    config.model.vlm.freeze_vision = config.model.vlm.freeze_llm = True
    config.train.global_batch = 4
    batch = synthetic_batch(config, 4)
    trainer = Trainer(config, parallel.make_mesh(config.train.mesh, jax.devices()[:1]))
    state = trainer.init_state(0)
    before = jax.device_get(state.params["params"])
    for _ in range(2):
        state, _ = trainer.step(state, trainer.global_batch(batch))
    after = jax.device_get(state.params["params"])
    change = lambda *path: max(float(np.abs(a - b).max()) for a, b in zip(
        jax.tree.leaves(_get(before, path)), jax.tree.leaves(_get(after, path))))
    assert change("vlm", "dino") == change("vlm", "siglip") == change("vlm", "llm") == 0.0
    assert change("vlm", "projector") > 0 and change("pen") > 0 and change("action_expert") > 0


def _get(tree, path):
    for k in path:
        tree = tree[k]
    return tree


@pytest.mark.slow
def test_tiny_model_loss_falls_on_a_real_rlds_dataset(tmp_path):
    from geovla_jax.training import loop
    from geovla_jax.data import rlds_writer
    from geovla_jax.data.toy_episodes import SIZE, make_episode
    rlds_writer.write_rlds_dataset([make_episode(i, 12) for i in range(6)], data_dir=tmp_path / "data", name="toy",
                                   image_shape=(SIZE, SIZE, 3), depth_shape=(SIZE, SIZE))
    config = _tiny(60)
    config.data.source, config.data.data_dir = "rlds", str(tmp_path / "data")
    config.data.datasets = (("toy", 1.0),)
    config.data.shuffle_buffer = 100
    config.train.ckpt_every = 1000
    loop.train(config, str(tmp_path / "work"), progress=False)
    import json
    with open(tmp_path / "work" / "metrics.jsonl") as f:
        losses = [json.loads(line)["train/loss"] for line in f]
    assert len(losses) == 60
    first, last = np.mean(losses[:5]), np.mean(losses[-10:])
    assert last < 0.6 * first, f"loss fell only from {first:.3f} to {last:.3f}"


def test_periodic_actions_fall_on_their_steps_and_the_last():
    from geovla_jax.training.loop import is_due
    assert [s for s in range(1, 13) if is_due(s, 5, 12)] == [5, 10, 12]
    assert [s for s in range(1, 13) if is_due(s, 0)] == []          # 0 = never
    assert [s for s in range(1, 7) if is_due(s, 2)] == [2, 4, 6]


def test_learning_rate_schedules_and_what_the_step_logs(tiny_config):
    from geovla_jax.shared.errors import ConfigError
    from geovla_jax.training.optimizer import has_schedule, learning_rate
    c = tiny_config.copy_and_resolve_references()
    c.train.steps, c.train.lr = 100, 1e-3
    assert learning_rate(c) == 1e-3 and not has_schedule(c)           # the paper's constant lr: a float
    c.train.warmup_steps = 10
    lr = learning_rate(c)
    np.testing.assert_allclose([lr(0), lr(5), lr(10), lr(99)], [0.0, 5e-4, 1e-3, 1e-3], rtol=1e-6)
    c.train.lr_schedule, c.train.final_lr_ratio = "cosine", 0.1
    lr = learning_rate(c)
    mid = 1e-4 + (1e-3 - 1e-4) * 0.5 * (1 + np.cos(np.pi * 45 / 90))  # halfway through the decay
    np.testing.assert_allclose([lr(0), lr(10), lr(55), lr(100)], [0.0, 1e-3, mid, 1e-4], rtol=1e-5)
    c.train.lr_schedule = "linear"
    with pytest.raises(ConfigError, match="train.lr_schedule='linear'"):
        learning_rate(c)
    c.train.lr_schedule, c.train.warmup_steps = "constant", 100
    with pytest.raises(ConfigError, match="warmup_steps=100"):
        learning_rate(c)


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_the_step_reports_the_lr_it_applied_only_under_a_schedule(schedule):
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.models.geovla import GeoVLA
    from geovla_jax.training.optimizer import make_optimizer
    from geovla_jax.training.state import create_train_state
    from geovla_jax.training.step import train_step
    config = slim_tiny_config()
    config.train.lr_schedule, config.train.warmup_steps = schedule, 0
    model = GeoVLA(config.model)
    batch = synthetic_batch(config, 2)
    state = jax.eval_shape(lambda r: create_train_state(config, model, batch, r, make_optimizer(config, None)),
                           jax.random.PRNGKey(0))
    _, metrics = jax.eval_shape(lambda s, b: train_step(config, model, make_optimizer(config, s.params), s, b),
                                state, batch)
    assert ("lr" in metrics) is (schedule == "cosine")

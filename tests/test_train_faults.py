"""Training survives faults: SIGKILL at random points, SIGTERM, and non-finite steps."""

import os
import random
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_slim import cli_flags, slim_tiny_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 12


def _cmd(workdir, steps=STEPS, checkpoint=None):
    return [sys.executable, os.path.join(ROOT, "train.py"), "--config=configs/libero.py:tiny",
            f"--workdir={workdir}", f"--config.train.steps={steps}", "--config.train.ckpt_every=1",
            "--config.train.log_every=1", "--config.train.max_to_keep=2", *cli_flags(),
            *([f"--config.model.vlm.checkpoint={checkpoint}"] if checkpoint else [])]


@pytest.fixture(scope="module")
def openvla_dir(tmp_path_factory):
    """A tiny OpenVLA-layout checkpoint of the slim config's VLM: the killed runs fine-tune from it."""
    from openvla_checkpoint import write_openvla_dir
    path = tmp_path_factory.mktemp("openvla") / "openvla-tiny"
    write_openvla_dir(path, slim_tiny_config().model.vlm)
    return path


@pytest.fixture(scope="module")
def env():
    # conftest's persistent compilation cache is inherited: restarts skip the compile.
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]))


def _final_params(workdir):
    from geovla_jax import checkpoints
    from geovla_jax.checkpoints.orbax_store import restore_params
    config, _, manager, step = checkpoints.load_for_inference(str(workdir))
    try:
        params = restore_params(manager, step, config)
    finally:
        manager.close()
    return step, jax.tree.map(np.asarray, params)


def _steps_saved(workdir):
    d = os.path.join(workdir, "checkpoints")
    return sorted(int(x) for x in os.listdir(d) if x.isdigit()) if os.path.isdir(d) else []


# The in-process tests come first: they compile the slim train step into the persistent cache, which
# the train.py subprocesses below then read instead of compiling it again.
@pytest.mark.slow
def test_non_finite_steps_are_skipped_counted_and_then_stop_training(tmp_path):
    from geovla_jax.shared import parallel
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.training.trainer import Trainer
    config = slim_tiny_config()          # the batch size of train.py's tiny runs: one shared compile
    good = synthetic_batch(config, config.train.global_batch)
    bad = dict(good, actions=np.full_like(good["actions"], np.nan))
    trainer = Trainer(config, parallel.make_mesh(config.train.mesh, jax.devices()[:1]))
    state = trainer.init_state(0)
    before = jax.device_get(state.params)
    state, metrics = trainer.step(state, trainer.global_batch(bad))
    assert float(metrics["finite"]) == 0.0
    assert int(state.nonfinite_steps) == 1 and int(state.nonfinite_total) == 1
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(jax.device_get(state.params))):
        np.testing.assert_array_equal(x, y)
    state, metrics = trainer.step(state, trainer.global_batch(good))
    assert float(metrics["finite"]) == 1.0 and int(state.nonfinite_steps) == 0 and int(state.nonfinite_total) == 1
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.params))


@pytest.mark.slow
def test_consecutive_non_finite_steps_stop_training_with_a_checkpoint_and_a_clear_error(tmp_path):
    from geovla_jax.training import loop
    from geovla_jax.data.synthetic import synthetic_batches, synthetic_statistics
    config = slim_tiny_config()          # max_nonfinite as configured (10): it is baked into the shared step
    config.train.steps, config.train.ckpt_every = 50, 1000      # the checkpoint is the halt's own
    limit = config.train.max_nonfinite
    # NaN targets (the point map masks NaN geometry itself): the loss and gradients become NaN
    poisoned = (dict(b, actions=np.full_like(b["actions"], np.nan))
                for b in synthetic_batches(config, config.train.global_batch))
    with pytest.raises(loop.NonFiniteError, match=f"{limit} consecutive steps"):
        loop.train(config, str(tmp_path), data=(poisoned, synthetic_statistics(config)), progress=False)
    assert _steps_saved(tmp_path) == [limit]


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_matches_an_uninterrupted_run(tmp_path, env, openvla_dir):
    """With OpenVLA weights loaded at the start, as the paper run does. The uninterrupted reference runs
    in this process (loop.train with train.py's config): the killed train.py runs must match it bit for bit."""
    from geovla_jax.training import loop
    ref = tmp_path / "ref"
    config = slim_tiny_config()
    config.train.steps, config.train.ckpt_every, config.train.log_every, config.train.max_to_keep = STEPS, 1, 1, 2
    config.model.vlm.checkpoint = str(openvla_dir)
    loop.train(config, str(ref), progress=False)
    rng = random.Random(0)
    run = tmp_path / "killed"
    kills = 0
    while kills < 2:   # the second kill strikes a resumed run; a third cost CI ~40 s for no new case
        proc = subprocess.Popen(_cmd(run, checkpoint=openvla_dir), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        start = _steps_saved(run)[-1:] or [0]
        # wait until this run has made progress, then kill it at a random moment
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None and (_steps_saved(run)[-1:] or [0])[0] <= start[0]:
            time.sleep(0.2)
        time.sleep(rng.uniform(0.0, 1.5))
        if proc.poll() is not None:
            break  # finished before we could kill it
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        # the newest checkpoint left behind is complete and readable (orbax renames only finished saves)
        if _steps_saved(run):
            step, _ = _final_params(run)
            assert step == _steps_saved(run)[-1]
    assert kills >= 2, "the run finished before it could be killed twice; raise STEPS"
    subprocess.run(_cmd(run, checkpoint=openvla_dir), cwd=ROOT, env=env, check=True, capture_output=True,
                   timeout=900)
    step_a, a = _final_params(ref)
    step_b, b = _final_params(run)
    assert step_a == step_b == STEPS
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_sigterm_saves_and_exits_zero_and_the_resume_reuses_the_compiled_step(tmp_path, env):
    """SIGTERM: a checkpoint at the next step boundary, exit 0. The run's own compilation cache (no
    JAX_COMPILATION_CACHE_DIR: it lives in <workdir>/xla_cache) then serves the resumed run: it adds no
    entry, i.e. it compiled nothing that takes a second, its train step included."""
    own_cache = {k: v for k, v in env.items() if not k.startswith("JAX_PERSISTENT_CACHE") and
                 k != "JAX_COMPILATION_CACHE_DIR"}
    run = tmp_path / "term"
    proc = subprocess.Popen(_cmd(run, steps=10_000), cwd=ROOT, env=own_cache, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and not _steps_saved(run):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out[-3000:]
    saved = _steps_saved(run)
    assert saved and saved[-1] < 10_000
    step, _ = _final_params(run)
    assert step == saved[-1]
    cache = run / "xla_cache"
    entries = set(os.listdir(cache))
    assert entries, "the first run wrote no compilation cache"
    resume = subprocess.run(_cmd(run, steps=step + 2), cwd=ROOT, env=own_cache, capture_output=True, text=True,
                            timeout=600)
    assert resume.returncode == 0, resume.stdout[-2000:] + resume.stderr[-2000:]
    assert _final_params(run)[0] == step + 2
    assert set(os.listdir(cache)) == entries, "the resumed run recompiled: " + str(set(os.listdir(cache)) - entries)

"""The disk and the work dir: a full disk during a checkpoint, a work dir that turns read-only mid-run or is
not writable at the start, SIGTERM while a checkpoint is being written.

Each ends with a clear error (SIGTERM: a clean stop), the previous checkpoint intact, and a resume from it
equal to an uninterrupted run. The disk is a real tmpfs (tests/small_disk.py), filled or remounted
read-only between two steps by the data source, which the test owns. Every run trains the same slim
config, so the loop's kept Trainer compiles it once for the module.
"""

import itertools
import logging
import os
import shutil
import signal
import time

import jax
import numpy as np
import pytest
from small_disk import SmallDisk
from tiny_slim import slim_tiny_config

from geovla_jax.checkpoints import integrity
from geovla_jax.shared.errors import StorageError

STEPS = 3


def _config():
    config = slim_tiny_config()
    config.train.steps, config.train.ckpt_every, config.train.log_every = STEPS, 1, 1
    return config


def _train(workdir, hook=lambda step: None, stop=None):
    """(final params, metrics) of a run whose synthetic batch s is seeded by s; hook(s) runs as batch s is
    drawn, i.e. after step s has been taken and its checkpoint queued."""
    from geovla_jax.data.synthetic import synthetic_batch, synthetic_statistics
    from geovla_jax.training import loop
    config = _config()

    def source(start):
        for step in itertools.count(start):
            hook(step)
            yield synthetic_batch(config, config.train.global_batch, seed=step)

    state, last = loop.train(config, str(workdir), stop=stop, progress=False,
                             data=(source, synthetic_statistics(config)))
    return jax.tree.map(np.asarray, jax.device_get(state.params)), last


def _wait_for(path, timeout=120.0):
    deadline = time.time() + timeout
    while not os.path.exists(path):
        assert time.time() < deadline, f"{path} did not appear"
        time.sleep(0.01)


def _saved(workdir, step):
    """Block until checkpoint `step` is complete (its file list is renamed in with it)."""
    _wait_for(os.path.join(workdir, "checkpoints", str(step), integrity.MANIFEST))


def _assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("uninterrupted"))[0]


@pytest.fixture(scope="module")
def disk(tmp_path_factory):
    mounted = SmallDisk.mount(tmp_path_factory.mktemp("small_disk") / "mnt")
    if isinstance(mounted, str):
        pytest.skip(mounted)
    yield mounted
    mounted.close()


@pytest.fixture
def workdir(disk, request):
    path = os.path.join(disk.path, request.node.name)
    yield path
    disk.read_only(False)
    disk.free()
    shutil.rmtree(path, ignore_errors=True)


def test_a_full_disk_during_a_checkpoint_is_named_and_the_resume_matches(disk, workdir, reference, caplog):
    def fill_after_step_1(step):
        if step == 1:
            _saved(workdir, 1)
            disk.fill()

    with pytest.raises(StorageError, match=r"checkpoint step 2 could not be written to .*No space left on device"
                                           r".*step 1 is the newest complete checkpoint"):
        _train(workdir, fill_after_step_1)
    checkpoints = os.path.join(workdir, "checkpoints")
    assert integrity.problems(os.path.join(checkpoints, "1")) == []
    assert f"2{integrity.TMP_MARK}" in os.listdir(checkpoints)       # the half-written step is left behind
    disk.free()
    with caplog.at_level(logging.WARNING):
        params, last = _train(workdir)
    assert f"2{integrity.TMP_MARK} is a checkpoint whose save was interrupted" in caplog.text
    assert "the newest complete step is step 1" in caplog.text and "resumed from step 1" in caplog.text
    assert last["step"] == STEPS
    _assert_same(params, reference)


def test_a_work_dir_turning_read_only_mid_run_is_named_and_the_resume_matches(disk, workdir, reference):
    def read_only_after_step_1(step):
        if step == 1:
            _saved(workdir, 1)
            disk.read_only()

    with pytest.raises(StorageError, match=r"metrics to .*metrics.jsonl .*Read-only file system"):
        _train(workdir, read_only_after_step_1)
    disk.read_only(False)
    assert integrity.problems(os.path.join(workdir, "checkpoints", "1")) == []
    params, _ = _train(workdir)
    _assert_same(params, reference)


def test_an_unwritable_work_dir_fails_before_anything_compiles(disk, workdir):
    os.makedirs(workdir)
    disk.read_only()
    from geovla_jax.training import loop
    started = time.time()
    with pytest.raises(StorageError, match=rf"the work dir {workdir} is not writable .*Read-only file system"):
        loop.train(_config(), workdir, progress=False)
    assert time.time() - started < 10


def test_sigterm_while_a_checkpoint_is_written_stops_cleanly_and_the_resume_matches(tmp_path, reference):
    from geovla_jax.training import loop
    workdir = str(tmp_path / "run")
    during = []

    def terminate_while_step_1_is_written(step):
        if step == 1:
            _wait_for(os.path.join(workdir, "checkpoints", f"1{integrity.TMP_MARK}"), timeout=10)
            os.kill(os.getpid(), signal.SIGTERM)
            during.append(os.path.exists(os.path.join(workdir, "checkpoints", f"1{integrity.TMP_MARK}")))

    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        _, last = _train(workdir, terminate_while_step_1_is_written, stop=loop.StopSignal())
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    assert during == [True], "the signal came after the checkpoint was written"
    assert last["step"] == 2 < STEPS                       # stopped at the next step boundary
    checkpoints = os.path.join(workdir, "checkpoints")
    assert sorted(os.listdir(checkpoints)) == ["1", "2"]   # the write in flight finished; nothing half-written
    assert all(integrity.problems(os.path.join(checkpoints, s)) == [] for s in ("1", "2"))
    params, last = _train(workdir)
    assert last["step"] == STEPS
    _assert_same(params, reference)

"""Orbax checkpoints of the train state, with the dataset statistics and config beside it.

Saving is asynchronous (training continues while arrays are written) and atomic: orbax writes to a
temporary directory and renames it when complete, so a crash mid-save leaves the previous
checkpoint as the latest readable one. A policy needs only `<workdir>/checkpoints/<step>/`, which
holds everything to act: params, statistics to un-normalise actions, and the config.
"""

from __future__ import annotations

import json
import logging
import os

import jax
import ml_collections
import orbax.checkpoint as ocp

ITEMS = ("state", "stats", "config")


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, incomplete, or does not fit the model."""


def _manager(directory: str, config=None, read_only: bool = False) -> ocp.CheckpointManager:
    t = config.train if config is not None else None
    options = ocp.CheckpointManagerOptions(
        max_to_keep=t.max_to_keep if t else None,
        keep_period=(t.keep_period or None) if t else None,
        enable_async_checkpointing=not read_only,
        create=not read_only,
        read_only=read_only,
    )
    return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=ITEMS)


def config_to_json(config) -> dict:
    return json.loads(config.to_json_best_effort()) if hasattr(config, "to_json_best_effort") else dict(config)


def config_from_json(d: dict) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(_tuples(d))


def _tuples(x):
    """JSON turns tuples into lists; configs use tuples (hashable, jit-static friendly)."""
    if isinstance(x, dict):
        return {k: _tuples(v) for k, v in x.items()}
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    return x


class Checkpointer:
    """Periodic saves under `<workdir>/checkpoints`, automatic resume from the latest step."""

    def __init__(self, workdir: str, config):
        self.directory = os.path.join(workdir, "checkpoints")
        self.config = config
        self.manager = _manager(self.directory, config)

    def latest_step(self):
        return self.manager.latest_step()

    def save(self, step: int, state, stats: dict, force: bool = False) -> bool:
        if self.manager.latest_step() == int(step):
            return False  # already saved (e.g. a periodic save on the final step)
        saved = self.manager.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), stats=ocp.args.JsonSave(stats),
                                    config=ocp.args.JsonSave(config_to_json(self.config))),
            force=force)
        if saved:
            logging.info("checkpoint %d queued in %s", step, self.directory)
        return saved

    def restore(self, abstract_state, step=None):
        """(state, stats) from `step` (default: latest), placed with abstract_state's shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        return restore_state(self.manager, step, abstract_state)

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()


def restore_state(manager, step, abstract_state):
    target = jax.tree.map(
        lambda x: ocp.utils.to_shape_dtype_struct(x) if hasattr(x, "shape") else x, abstract_state)
    try:
        out = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), stats=ocp.args.JsonRestore()))
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise CheckpointError(f"checkpoint step {step} in {manager.directory} cannot be restored into this "
                              f"model: {e}") from e
    return out.state, out.stats


def load_for_inference(checkpoint_dir: str, step=None):
    """(config, stats, manager, step) of a training work dir or its checkpoints dir, read-only."""
    directory = checkpoint_dir
    if os.path.isdir(os.path.join(directory, "checkpoints")):
        directory = os.path.join(directory, "checkpoints")
    if not os.path.isdir(directory):
        raise CheckpointError(f"checkpoint directory {checkpoint_dir!r} does not exist")
    manager = _manager(directory, read_only=True)
    step = manager.latest_step() if step is None else step
    if step is None:
        raise CheckpointError(f"no complete checkpoint in {directory!r}")
    meta = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore(),
                                                        stats=ocp.args.JsonRestore()))
    return config_from_json(meta.config), meta.stats, manager, step

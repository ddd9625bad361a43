"""Orbax checkpoints: the train state with everything a resumed run or a policy needs beside it.

Each step directory `<workdir>/checkpoints/<step>/` holds, written together and atomically (orbax
writes to a temporary directory and renames it when complete, so a crash mid-save leaves the previous
step as the latest readable one):
  state   the TrainState (params, optimizer moments, rng, counters), sharded as in training
  stats   dataset statistics (JSON): un-normalising actions needs them
  config  the resolved config (JSON), including the VLM architecture read from an OpenVLA checkpoint
  assets  files the policy needs that live outside the config (JSON): the SentencePiece tokenizer,
          so a step directory alone serves `GeoVLAPolicy.load` without the OpenVLA directory
  data    the data order's identity (JSON, `data.order_plan.data_state`): since the order is a pure function
          of (seed, step), the state's step is the data position, and this says which data it is over
Saving is asynchronous: training continues while arrays are written.
"""

from __future__ import annotations

import json
import logging
import os

import jax
import ml_collections
import orbax.checkpoint as ocp
from etils import epath

from geovla_jax.shared.errors import CheckpointError

ITEMS = ("state", "stats", "config", "assets", "data")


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
    """A saved config, on top of the current defaults of its variant: fields added to the configs since the
    checkpoint was written take their defaults, so older checkpoints keep loading."""
    saved = ml_collections.ConfigDict(_tuples(d))
    from geovla_jax.configs import libero

    try:
        base = libero.get_config(saved.get("variant", "paper"))
    except ValueError:
        return saved
    base.unlock()
    _overlay(base, saved)
    return base


def _overlay(base, saved) -> None:
    for key, value in saved.items():
        if isinstance(value, ml_collections.ConfigDict) and isinstance(base.get(key), ml_collections.ConfigDict):
            _overlay(base[key], value)
        else:
            with base.ignore_type():
                base[key] = value


def _tuples(x):
    """JSON turns tuples into lists; configs use tuples (hashable, jit-static friendly)."""
    if isinstance(x, dict):
        return {k: _tuples(v) for k, v in x.items()}
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    return x


# ---------------------------------------------------------------- training

class Checkpointer:
    """Periodic saves under `<workdir>/checkpoints`, automatic resume from the latest step."""

    def __init__(self, workdir: str, config, assets: dict | None = None):
        self.directory = os.path.join(workdir, "checkpoints")
        self.config = config
        self.assets = dict(assets or {})
        self.manager = _manager(self.directory, config)

    def latest_step(self):
        return self.manager.latest_step()

    def save(self, step: int, state, stats: dict, data_state: dict | None = None, force: bool = False) -> bool:
        if self.manager.latest_step() == int(step):
            return False  # already saved (e.g. a periodic save on the final step)
        items = dict(state=ocp.args.StandardSave(state), stats=ocp.args.JsonSave(stats),
                     config=ocp.args.JsonSave(config_to_json(self.config)),
                     assets=ocp.args.JsonSave(self.assets))
        if data_state is not None:
            items["data"] = ocp.args.JsonSave(data_state)
        saved = self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)
        if saved:
            logging.info("checkpoint %d queued in %s", step, self.directory)
        return saved

    def read_meta(self, step: int):
        """(config, assets) saved with `step`: what a resumed run takes from its own checkpoint."""
        items = dict(config=ocp.args.JsonRestore())
        if _has_item(self.directory, step, "assets"):
            items["assets"] = ocp.args.JsonRestore()
        out = self.manager.restore(step, args=ocp.args.Composite(**items))
        return config_from_json(out.config), (out.assets if "assets" in items else {}) or {}

    def restore(self, abstract_state, step=None):
        """(state, stats, data_state or None) of `step` (default: latest), placed on abstract_state's shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        target = jax.tree.map(
            lambda x: ocp.utils.to_shape_dtype_struct(x) if hasattr(x, "shape") else x, abstract_state)
        args = dict(state=ocp.args.StandardRestore(target), stats=ocp.args.JsonRestore())
        has_data = _has_item(self.directory, step, "data")
        if has_data:
            args["data"] = ocp.args.JsonRestore()
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(**args))
        except (ValueError, KeyError, FileNotFoundError) as e:
            raise CheckpointError(f"checkpoint step {step} in {self.manager.directory} cannot be restored into "
                                  f"this model: {e}") from e
        return out.state, out.stats, (out.data if has_data else None)

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()


def _has_item(directory: str, step: int, item: str) -> bool:
    """Whether a step directory holds `item` (checkpoints of earlier versions have no assets/data)."""
    return (epath.Path(directory) / str(step) / item).is_dir()


# ---------------------------------------------------------------- inference

def load_for_inference(checkpoint_dir: str, step=None):
    """(config, stats, manager, step) of a training work dir or its checkpoints dir, read-only."""
    directory = epath.Path(checkpoint_dir)
    if (directory / "checkpoints").is_dir():
        directory = directory / "checkpoints"
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint directory {checkpoint_dir!r} does not exist")
    directory = os.fspath(directory)
    manager = _manager(directory, read_only=True)
    step = manager.latest_step() if step is None else step
    if step is None:
        raise CheckpointError(f"no complete checkpoint in {directory!r}")
    meta = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore(),
                                                        stats=ocp.args.JsonRestore()))
    return config_from_json(meta.config), meta.stats, manager, step


def read_assets(manager, step: int) -> dict:
    """The step's assets ({} for checkpoints written before assets existed)."""
    if not _has_item(str(manager.directory), step, "assets"):
        return {}
    return manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore())).assets or {}


def restore_params(manager, step: int, config):
    """Only the params of a train-state checkpoint (no optimizer moments: a third of the bytes), on one device."""
    from geovla_jax.models.geovla import abstract_params

    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = {"params": jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                     abstract_params(config))}
    try:
        out = manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
            item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target), partial_restore=True)))
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise CheckpointError(f"checkpoint step {step} in {manager.directory} cannot be restored: its files are "
                              f"incomplete or corrupt (truncated?), or its params do not fit the model of the "
                              f"config: {e}") from e
    params = out.state["params"]
    missing = [jax.tree_util.keystr(k) for k, v in jax.tree_util.tree_leaves_with_path(params)
               if isinstance(v, jax.ShapeDtypeStruct)]
    if missing:
        raise CheckpointError(f"checkpoint step {step} in {manager.directory} lacks {len(missing)} params of the "
                              f"model its config builds (e.g. {missing[:3]}): was it written by another model "
                              "version?")
    return params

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
Saving is asynchronous: training continues while arrays are written. A save that fails (a full disk, a
read-only or vanished directory) is a StorageError naming the step and the newest step left intact.
Reading checks the step first (checkpoints/integrity.py: every file there at its written size, the
params' shapes those of the config's model); the newest step that passes is the one resumed or loaded,
and a damaged or half-written newer one is named in the log.
"""

from __future__ import annotations

import json
import logging
import os
import re

import jax
import ml_collections
import orbax.checkpoint as ocp
from etils import epath

from geovla_jax.checkpoints import integrity
from geovla_jax.shared import parallel
from geovla_jax.shared.errors import CheckpointError, StorageError

log = logging.getLogger(__name__)
ITEMS = ("state", "stats", "config", "assets", "data")


def _manager(directory: str, config=None, read_only: bool = False, on_finalize=None) -> ocp.CheckpointManager:
    """on_finalize: called by orbax's save thread once a step's files are written, before the rename."""
    t = config.train if config is not None else None
    options = ocp.CheckpointManagerOptions(
        max_to_keep=t.max_to_keep if t else None,
        keep_period=(t.keep_period or None) if t else None,
        enable_async_checkpointing=not read_only,
        create=not read_only,
        read_only=read_only,
        async_options=ocp.AsyncOptions(post_finalization_callback=on_finalize) if on_finalize else None,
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
    """Periodic saves under `<workdir>/checkpoints`, automatic resume from the newest complete step."""

    def __init__(self, workdir: str, config, assets: dict | None = None):
        self.directory = os.path.join(workdir, "checkpoints")
        self.config = config
        self.assets = dict(assets or {})
        self._writing = None          # the step orbax is writing in the background
        try:
            self.manager = _manager(self.directory, config, on_finalize=self._list_files)
        except OSError as err:
            raise StorageError(f"cannot create the checkpoint directory {self.directory}: {err}") from err

    def _list_files(self):
        """orbax's post-finalization hook: the step's file list goes into its temporary directory, which
        orbax renames next, so the list is part of the atomic save."""
        if jax.process_index() != 0:
            return
        root = epath.Path(self.directory)
        tmp = sorted(root.glob(f"{self._writing}{integrity.TMP_MARK}*"))
        integrity.write_manifest(tmp[-1] if tmp else root / str(self._writing))

    def latest_step(self):
        """The newest complete step (None: none). A damaged or half-written newer step is named in the log
        and moved aside to `<step>.incomplete` (kept for inspection; the step can be saved again)."""
        step, rejected = integrity.newest_complete(self.directory, self.manager.all_steps())
        if rejected:
            if jax.process_index() == 0:
                for bad, _ in rejected:
                    _move_aside(epath.Path(self.directory) / str(bad))
            parallel.barrier("checkpoints moved aside")
            self.manager.reload()
        return step

    def save(self, step: int, state, stats: dict, data_state: dict | None = None, force: bool = False) -> bool:
        self.wait()                   # a failure of the previous save is reported as that step's
        if self.manager.latest_step() == int(step):
            return False  # already saved (e.g. a periodic save on the final step)
        items = dict(state=ocp.args.StandardSave(state), stats=ocp.args.JsonSave(stats),
                     config=ocp.args.JsonSave(config_to_json(self.config)),
                     assets=ocp.args.JsonSave(self.assets))
        if data_state is not None:
            items["data"] = ocp.args.JsonSave(data_state)
        self._writing = int(step)
        try:
            saved = self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)
        except Exception as err:      # noqa: BLE001 - any failure to write is named with the step
            raise self._write_error(err) from err
        if saved:
            log.info("checkpoint %d queued in %s", step, self.directory)
        return saved

    def _write_error(self, err) -> StorageError:
        step, self._writing = self._writing, None
        latest = self.manager.latest_step()
        intact = f"step {latest} is the newest complete checkpoint" if latest is not None else "no step is complete"
        return StorageError(f"checkpoint step {step} could not be written to {self.directory} ({_reason(err)}). It is "
                            f"discarded and {intact}: free space or make the directory writable, then rerun to "
                            f"resume from there. ({type(err).__name__}: {str(err)[:300]})")

    def read_meta(self, step: int):
        """(config, assets) saved with `step`: what a resumed run takes from its own checkpoint."""
        items = dict(config=ocp.args.JsonRestore())
        if _has_item(self.directory, step, "assets"):
            items["assets"] = ocp.args.JsonRestore()
        out = _restore(self.manager, step, items)
        return config_from_json(out.config), (out.assets if "assets" in items else {}) or {}

    def read_data(self, step: int):
        """The data state saved with `step` (None for checkpoints without one)."""
        if not _has_item(self.directory, step, "data"):
            return None
        return _restore(self.manager, step, dict(data=ocp.args.JsonRestore())).data

    def restore(self, abstract_state, step=None):
        """(state, stats, data_state or None) of `step` (default: latest), placed on abstract_state's shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        integrity.check_step(self.directory, step)
        _check_param_shapes(self.directory, step, {"params": abstract_state.params})
        target = jax.tree.map(
            lambda x: ocp.utils.to_shape_dtype_struct(x) if hasattr(x, "shape") else x, abstract_state)
        args = dict(state=ocp.args.StandardRestore(target), stats=ocp.args.JsonRestore())
        has_data = _has_item(self.directory, step, "data")
        if has_data:
            args["data"] = ocp.args.JsonRestore()
        out = _restore(self.manager, step, args, "cannot be restored into this model")
        return out.state, out.stats, (out.data if has_data else None)

    def wait(self):
        """Until the background save is written; its failure is a StorageError naming the step."""
        try:
            self.manager.wait_until_finished()
        except Exception as err:      # noqa: BLE001
            raise self._write_error(err) from err
        self._writing = None

    def close(self):
        try:
            self.wait()
        finally:
            self.manager.close()


def _reason(err) -> str:
    """The operating system's word for a failed write ('[Errno 28] No space left on device'), which
    tensorstore buries in a long message as os_error_code."""
    if isinstance(err, OSError) and err.errno:
        return f"[Errno {err.errno}] {err.strerror}"
    code = re.search(r"os_error_code='?(\d+)", str(err))
    if code:
        return f"[Errno {code[1]}] {os.strerror(int(code[1]))}"
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:200]


def _move_aside(step_dir) -> None:
    target = step_dir.parent / f"{step_dir.name}.incomplete"
    n = 1
    while target.exists():
        n += 1
        target = step_dir.parent / f"{step_dir.name}.incomplete{n}"
    step_dir.rename(target)
    log.warning("moved the damaged checkpoint %s to %s", step_dir, target)


def _restore(manager, step: int, items: dict, what: str = "cannot be read"):
    """manager.restore of `items`, its failures a CheckpointError naming the step directory."""
    try:
        return manager.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:            # noqa: BLE001 - tensorstore, JSON and orbax errors alike
        raise CheckpointError(f"checkpoint step {step} in {manager.directory} {what} ({', '.join(items)}): "
                              f"{type(e).__name__}: {e}") from e


def _check_param_shapes(directory, step: int, params) -> None:
    """The params a config builds ({'params': a tree of ShapeDtypeStructs}, as in the saved train state)
    against those the step saved."""
    found = integrity.shape_mismatches(epath.Path(directory) / str(step), params)
    missing = [f.split(" ")[0] for f in found if f.endswith("not in the checkpoint")]
    differ = [f for f in found if not f.endswith("not in the checkpoint")]
    where = f"checkpoint step {step} in {directory}"
    if missing:
        raise CheckpointError(f"{where} lacks {len(missing)} params of the model its config builds (e.g. "
                              f"{missing[:3]}): was it written by another model version?")
    if differ:
        raise CheckpointError(f"{where}: the params saved in {epath.Path(directory) / str(step) / 'state'} do not "
                              f"fit the model of the config ({epath.Path(directory) / str(step) / 'config'} for a "
                              f"loaded policy): {len(differ)} differ in shape, e.g. " + "; ".join(differ[:3]))


def _has_item(directory: str, step: int, item: str) -> bool:
    """Whether a step directory holds `item` (checkpoints of earlier versions have no assets/data)."""
    return (epath.Path(directory) / str(step) / item).is_dir()


# ---------------------------------------------------------------- inference

def load_for_inference(checkpoint_dir: str, step=None):
    """(config, stats, manager, step) of a training work dir or its checkpoints dir, read-only; step None:
    the newest complete one (a damaged or half-written newer step is named in the log)."""
    directory = epath.Path(checkpoint_dir)
    if (directory / "checkpoints").is_dir():
        directory = directory / "checkpoints"
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint directory {checkpoint_dir!r} does not exist")
    directory = os.fspath(directory)
    manager = _manager(directory, read_only=True)
    if step is None:
        step, rejected = integrity.newest_complete(directory, manager.all_steps())
        if step is None:
            manager.close()
            raise CheckpointError(f"no complete checkpoint in {directory!r}" + "".join(
                f"; checkpoint step {s} in {directory} is incomplete or damaged: {'; '.join(p[:2])}"
                for s, p in rejected))
    else:
        try:
            integrity.check_step(directory, step)
        except CheckpointError:
            manager.close()
            raise
    meta = _restore(manager, step, dict(config=ocp.args.JsonRestore(), stats=ocp.args.JsonRestore()))
    return config_from_json(meta.config), meta.stats, manager, step


def read_assets(manager, step: int) -> dict:
    """The step's assets ({} for checkpoints written before assets existed)."""
    if not _has_item(str(manager.directory), step, "assets"):
        return {}
    return _restore(manager, step, dict(assets=ocp.args.JsonRestore())).assets or {}


def restore_params(manager, step: int, config):
    """Only the params of a train-state checkpoint (no optimizer moments: a third of the bytes), on one device."""
    from geovla_jax.models.geovla import abstract_params

    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = {"params": jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                     abstract_params(config))}
    _check_param_shapes(manager.directory, step, target)
    out = _restore(manager, step, dict(state=ocp.args.PyTreeRestore(
        item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target), partial_restore=True)),
        "cannot be restored: its files are incomplete or corrupt (truncated?), or its params do not fit the "
        "model of the config")
    params = out.state["params"]
    missing = [jax.tree_util.keystr(k) for k, v in jax.tree_util.tree_leaves_with_path(params)
               if isinstance(v, jax.ShapeDtypeStruct)]
    if missing:   # the shape check above should have said so: a partial restore must never pass silently
        raise CheckpointError(f"checkpoint step {step} in {manager.directory} lacks {len(missing)} params of the "
                              f"model its config builds (e.g. {missing[:3]}): was it written by another model "
                              "version?")
    return params

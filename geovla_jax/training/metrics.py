"""One sink for a run's scalars: metrics.jsonl always, TensorBoard and Weights & Biases as configured.

The loop hands every scalar it logs (train metrics, rates, in-training evaluation) to `write` once;
this module decides where it goes, so no two places format the same numbers. Only process 0 writes.
- `<workdir>/metrics.jsonl`: one JSON object per write, with its step; readable without any tool.
- TensorBoard (`config.log.tensorboard`, needs tensorboardX): `<workdir>/tensorboard`, tags as given.
- W&B (`config.log.wandb` = a project name; off when empty): the run id is kept in
  `<workdir>/wandb_run_id`, so a resumed run continues the same W&B run. `config.log.wandb_mode`
  ("online" | "offline" | "disabled", "" = W&B's own default / WANDB_MODE) and `wandb_entity` pass through.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import uuid

from geovla_jax.checkpoints import config_to_json
from geovla_jax.shared.errors import ConfigError, StorageError

log = logging.getLogger(__name__)


class MetricsWriter:
    """`write(step, scalars)` to every configured sink; `close()` flushes them."""

    def __init__(self, workdir: str, config, *, is_main: bool = True):
        self.enabled = is_main
        self.path = os.path.join(workdir, "metrics.jsonl")
        self._tb = self._wandb = None
        if not is_main:
            return
        os.makedirs(workdir, exist_ok=True)
        if config.log.tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                log.warning("tensorboardX not installed: no TensorBoard scalars (metrics.jsonl has them)")
            else:
                self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
        if config.log.wandb:
            self._wandb = _start_wandb(workdir, config)

    def write(self, step: int, scalars: dict) -> None:
        if not self.enabled:
            return
        scalars = {k: float(v) for k, v in scalars.items()}
        with _storage(f"append step {step}'s metrics to {self.path}"):
            with open(self.path, "a") as f:
                f.write(json.dumps(dict(scalars, step=int(step))) + "\n")
            if self._tb is not None:
                for k, v in scalars.items():
                    self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log(scalars, step=int(step))

    def close(self) -> None:
        tb, wb, self._tb, self._wandb = self._tb, self._wandb, None, None
        if tb is not None:
            with _storage(f"flush the TensorBoard events in {tb.logdir}"):
                tb.close()
        if wb is not None:
            wb.finish()


@contextlib.contextmanager
def _storage(what: str):
    """An OSError inside becomes a StorageError saying what could not be written, and what is intact."""
    try:
        yield
    except OSError as err:
        raise StorageError(f"cannot {what} ({err}): the work dir is full or no longer writable; the newest "
                           "complete checkpoint is intact, and a rerun resumes from it once the disk has room"
                           ) from err


def _start_wandb(workdir: str, config):
    try:
        import wandb
    except ImportError:
        raise ConfigError(f"config.log.wandb={config.log.wandb!r} needs the wandb package (pip install wandb), "
                          "or set --config.log.wandb='' to log without it") from None
    id_file = os.path.join(workdir, "wandb_run_id")
    if os.path.exists(id_file):
        with open(id_file) as f:
            run_id = f.read().strip()
    else:
        run_id = uuid.uuid4().hex[:12]          # W&B run ids are [a-z0-9]
        with open(id_file, "w") as f:
            f.write(run_id)
    kwargs = dict(project=config.log.wandb, id=run_id, resume="allow", dir=workdir, config=config_to_json(config),
                  name=os.path.basename(os.path.abspath(workdir)))
    if config.log.wandb_entity:
        kwargs["entity"] = config.log.wandb_entity
    if config.log.wandb_mode:
        kwargs["mode"] = config.log.wandb_mode
    return wandb.init(**kwargs)

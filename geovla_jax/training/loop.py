"""The training loop: data -> sharded train state -> steps, with checkpoints, logs, evaluation and resume.

`train(config, workdir)` is what `python train.py` runs (train.py is only its command line); the demo,
the ablation harness and tests call it directly. It sits on top of every other layer (it evaluates the
policy in training), as big_vision's train.py sits above its evaluators: read it top to bottom.

Start-up, in order (every check before anything compiles or a tensor is read):
1. A GeoVLA checkpoint in `workdir` wins: the run resumes from its latest step, with the VLM
   architecture and tokenizer stored in it (the OpenVLA directory is not read again, and need not exist).
2. Otherwise, when `model.vlm.checkpoint` names an OpenVLA directory, the VLM architecture is taken from
   its config.json (fields that differ from the config are logged), its tokenizer is copied into every
   checkpoint step, and its tensors are read straight onto the train state's FSDP shardings
   (`weights.sharded`); the PEN and the action expert start from their random init.
3. The data iterator starts at the resumed step: its order is a pure function of (seed, step), so
   resuming costs the same at step 10 as at step 10,000.
SIGTERM/SIGINT (with a `StopSignal`): save at the next step boundary and return. Multi-host: one
process per host (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID, or SLURM), each reading
its own share of the data.
"""

from __future__ import annotations

import logging
import os
import signal
import time

from geovla_jax.shared.errors import ConfigError, DatasetError, NonFiniteError, StorageError

# Fields of config.model.vlm that an OpenVLA checkpoint's config.json decides.
VLM_ARCHITECTURE = ("image_size", "dino", "siglip", "llm", "projector_hidden")


def check_config(config, resuming: bool = False) -> None:
    """Fail before any compilation where a required input is missing.

    resuming: a GeoVLA checkpoint will be restored, so the OpenVLA directory is not needed.
    """
    vlm, data = config.model.vlm, config.data
    if not vlm.checkpoint:
        raise ConfigError("config.model.vlm.checkpoint is empty: set it to an HF-format OpenVLA checkpoint "
                          "directory (--config.model.vlm.checkpoint=/path/to/openvla-7b), or to 'none' for "
                          "random initialisation")
    if not resuming and vlm.checkpoint not in ("", "none"):
        if not os.path.isdir(vlm.checkpoint):
            raise ConfigError(f"config.model.vlm.checkpoint={vlm.checkpoint!r} is not a directory")
        if not os.path.isfile(os.path.join(vlm.checkpoint, "config.json")):
            raise ConfigError(f"config.model.vlm.checkpoint={vlm.checkpoint!r} has no config.json: it is not an "
                              "HF-format OpenVLA checkpoint directory")
    if data.source == "rlds":
        from geovla_jax.data import mixture, tfds_dir
        try:
            mixture.dataset_entries(config)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if not data.data_dir:
            raise ConfigError("config.data.data_dir is empty: set it to the TFDS data dir holding "
                              f"{[e[0] for e in data.datasets]} (--config.data.data_dir=/path/to/tfds)")
        if not tfds_dir.isdir(data.data_dir):   # through tf.io.gfile: gs:// and other remote dirs too
            raise ConfigError(f"config.data.data_dir={data.data_dir!r} does not exist")


def with_vlm_architecture(config, vlm_source, where: str):
    """`config` with the VLM architecture fields of `vlm_source` (a config.model.vlm-like ConfigDict).

    Logs every field that changes, so a config that meant another VLM is visible in the log.
    """
    vlm = config.model.vlm
    changed = [f"{k}: {vlm[k]!r} -> {vlm_source[k]!r}" for k in VLM_ARCHITECTURE
               if k in vlm_source and (vlm[k].to_dict() if hasattr(vlm[k], "to_dict") else vlm[k])
               != (vlm_source[k].to_dict() if hasattr(vlm_source[k], "to_dict") else vlm_source[k])]
    if changed:
        logging.warning("VLM architecture from %s differs from the config's; using %s's:\n  %s", where, where,
                        "\n  ".join(changed))
    config = config.copy_and_resolve_references()
    with config.unlocked():
        for k in VLM_ARCHITECTURE:
            if k in vlm_source:
                config.model.vlm[k] = vlm_source[k]
    return config


def make_data(config, seed: int, start_step: int = 0, tokenizer=None, skipped=None):
    """(iterator of this process's numpy batches from `start_step` on, statistics dict); skipped: what the
    run skipped before `start_step` (data.bad_records='skip'; its checkpoint's data state has it)."""
    from geovla_jax.data import dataset_statistics, train_batches
    return (train_batches.make_train_iterator(config, seed=seed, start_step=start_step, tokenizer=tokenizer,
                                              skipped=skipped, until_step=config.train.steps),
            dataset_statistics.load_or_compute_statistics(config))


def _injected(data, start: int):
    """`train(data=(source, stats))`: source is a function start_step -> iterator, or an iterator (fresh runs)."""
    source, stats = data
    if callable(source):
        return source(start), stats
    if start:
        raise ConfigError(f"train(data=...): resuming at step {start} needs a function start_step -> iterator of "
                          "batches, not an iterator (which cannot be positioned without replaying it)")
    return source, stats


def make_eval_hook(config, stats, tokenizer=None):
    """`hook(params, step) -> scalars` running the MJX suite of config.eval on the current params, or None.

    Enabled by config.train.eval_every > 0; evaluates config.train.eval_episodes initial states per task
    with config.eval's suite, batch, image size, horizon and execution strategy (open loop k or the
    adaptive ensemble), as eval.py does. Process 0 only.
    """
    import jax
    if not config.train.eval_every or jax.process_index() != 0:
        return None
    from geovla_jax import evaluation
    from geovla_jax.serving.policy import GeoVLAPolicy

    e = config.eval

    def hook(params, step):
        policy = GeoVLAPolicy(config, jax.device_get(params), stats, tokenizer, seed=step)
        res = evaluation.evaluate(policy, e.suite, episodes_per_task=config.train.eval_episodes,
                                  image_size=e.image_size or config.model.vlm.image_size,
                                  batch_size=e.batch_size, max_steps=e.max_steps or None,
                                  strategy_fn=evaluation.strategy_factory(e), progress=False)
        return {"eval/success_rate": res["success_rate"], "eval/episodes": res["episodes"], "eval/wall_s": res["wall_s"]}

    return hook


class StopSignal:
    """Turns SIGTERM/SIGINT into a flag checked at step boundaries (a save, then a clean exit)."""

    def __init__(self):
        self.received = None
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)

    def _handle(self, signum, _frame):
        self.received = signal.Signals(signum).name


def is_due(step: int, every: int, last: int | None = None) -> bool:
    """Whether a periodic action (log, checkpoint, evaluation) of period `every` (0 = never) falls on
    `step`; `last` (the final step) is due too."""
    return (every > 0 and step % every == 0) or step == last


def enable_compilation_cache(workdir: str) -> str | None:
    """A persistent XLA compilation cache, so a resumed run loads its compiled step instead of
    recompiling it (about 90 s for the tiny config on 2 CPU cores, minutes for 7B).

    Where JAX_COMPILATION_CACHE_DIR (or jax.config) already names a directory, that one is used;
    otherwise `<workdir>/xla_cache`. Once a process has a cache directory it keeps it (JAX reads the
    setting once), so later runs in the same process share the first one's. Returns the directory.
    """
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    path = os.path.join(os.path.abspath(workdir), "xla_cache")
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def check_workdir(workdir: str) -> None:
    """Fail before anything compiles when the work dir cannot be written (checkpoints, logs and metrics
    go there): a file is written and removed."""
    from geovla_jax.shared import files

    probe = os.path.join(workdir, f".writable.{os.getpid()}")
    try:
        os.makedirs(workdir, exist_ok=True)
        files.write_text(probe, "")
        os.remove(probe)
    except OSError as err:
        raise StorageError(f"the work dir {workdir} is not writable ({err}); checkpoints and logs go there: "
                           "pass a writable --workdir") from err


_TRAINERS: dict = {}      # the compiled programs of the last (config, mesh) this process trained


def trainer_for(config, mesh):
    """The Trainer of (config, mesh), kept for the next run of a config with the same programs in this
    process (a sweep's repeat, a resume after an error, the tests): tracing and loading its programs is
    most of a short run's cost. Every field is part of the key except the data pipeline's own: of
    config.data the programs read only what `transforms.model_inputs` reads (transforms.STEP_DATA_FIELDS)."""
    from geovla_jax.shared.transforms import STEP_DATA_FIELDS
    from geovla_jax.training.trainer import Trainer

    keyed = config.copy_and_resolve_references()
    with keyed.unlocked():
        keyed.data = {k: keyed.data[k] for k in STEP_DATA_FIELDS}
    key = (keyed.to_json_best_effort(sort_keys=True), mesh.axis_names, mesh.devices.shape,
           tuple(d.id for d in mesh.devices.flat))
    if key not in _TRAINERS:
        _TRAINERS.clear()
        _TRAINERS[key] = Trainer(config, mesh)
    return _TRAINERS[key]


def _start_from(ckpt, config):
    """(the checkpoint step to resume from or None, config, assets): a GeoVLA checkpoint in the workdir wins (its VLM architecture and
    tokenizer; OpenVLA's weights are never read again); else the OpenVLA directory's architecture and
    tokenizer, its headers checked before anything compiles."""
    from geovla_jax import checkpoints

    latest = ckpt.latest_step()
    if latest is not None:
        saved_config, assets = ckpt.read_meta(latest)
        config = with_vlm_architecture(config, saved_config.model.vlm, f"the checkpoint at step {latest}")
        check_config(config, resuming=True)
        return latest, config, assets
    check_config(config)
    if config.model.vlm.checkpoint in ("", "none"):
        return None, config, {}
    from geovla_jax.checkpoints import openvla
    config = with_vlm_architecture(config, openvla.read_vlm_config(config.model.vlm.checkpoint),
                                   config.model.vlm.checkpoint)
    openvla.check_files(config.model.vlm.checkpoint, config.model.vlm)   # headers only, before any compile
    return None, config, checkpoints.tokenizer_assets(config.model.vlm)


def _initial_state(trainer, ckpt, config, resume_step: int | None, data_state):
    """The state of `resume_step`'s checkpoint (its data order checked against this run's; a step-0
    checkpoint too), or with none a fresh one, OpenVLA's weights read straight onto the VLM's shardings
    when configured."""
    from geovla_jax.data import order_plan

    if resume_step is not None:
        state, _, saved_data = ckpt.restore(trainer.abstract_state, resume_step)
        if data_state is not None:
            order_plan.check_data_state(saved_data, data_state, allow_change=config.data.allow_order_change)
        logging.warning("resumed from step %d", resume_step)
        return state
    vlm_params = None
    if config.model.vlm.checkpoint not in ("", "none"):
        from geovla_jax.checkpoints import sharded
        vlm_params = sharded.load_sharded(config.model.vlm.checkpoint, config.model.vlm, trainer.abstract_vlm,
                                          trainer.state_sharding.params["params"]["vlm"])
    return trainer.init_state(config.seed, vlm_params)


def _gathered_params(state, step: int):
    """The params on every process's host view: each takes part in gathering what process 0 evaluates."""
    import jax
    from geovla_jax.shared import parallel

    if jax.process_count() == 1:
        return state.params
    from jax.experimental import multihost_utils
    parallel.barrier(f"gather for eval {step}")
    return multihost_utils.process_allgather(state.params, tiled=True)


def _close_after_error(*closables) -> None:
    """Close each, logging (not raising) what fails: the error that stopped training is the one to report."""
    for closable in closables:
        try:
            closable.close()
        except Exception:      # noqa: BLE001
            logging.exception("while closing %s after an error", type(closable).__name__)


def train(config, workdir: str, stop: StopSignal | None = None, progress: bool = True, data=None):
    """Train to config.train.steps (or until a stop signal); returns (state, final host-side metrics).

    data: optional (source, statistics) replacing the configured source; source(start_step) -> iterator of
    this process's numpy batches from that step on (or an iterator, for runs that start at step 0).
    """
    import jax
    from tqdm import tqdm

    from geovla_jax import checkpoints
    from geovla_jax.data import order_plan
    from geovla_jax.shared import parallel
    from geovla_jax.training import flops
    from geovla_jax.training.metrics import MetricsWriter

    parallel.initialize_distributed()
    check_workdir(workdir)
    if config.train.compilation_cache:
        enable_compilation_cache(workdir)
    ckpt = checkpoints.Checkpointer(workdir, config)
    resume_step, config, assets = _start_from(ckpt, config)
    start = resume_step or 0
    ckpt.config, ckpt.assets = config, assets     # saved with every step
    tokenizer = checkpoints.checkpoint_tokenizer(config, assets, f"{ckpt.directory}/{start}" if start else
                                                 "the OpenVLA checkpoint")
    trainer = trainer_for(config, parallel.make_mesh(config.train.mesh))
    skipped = (ckpt.read_data(start) or {}).get("skipped") if start and data is None else None
    batches, stats = (make_data(config, config.seed, start, tokenizer, skipped) if data is None
                      else _injected(data, start))
    data_state = order_plan.data_state(config, plan=getattr(batches, "plan", None)) if data is None else None
    state = _initial_state(trainer, ckpt, config, resume_step, data_state)

    def data_now():
        """The data state saved with a step: the order's identity, and what was skipped so far."""
        if data_state is None or not hasattr(batches, "skips"):
            return data_state
        return dict(data_state, skipped=batches.skips.to_json(batches.plan.sources))

    def skip_counts():
        """data.bad_records='skip': what was skipped so far (metrics.jsonl's data/skipped_*)."""
        return batches.skip_counts() if getattr(batches, "policy", "") == "skip" else {}

    main = jax.process_index() == 0
    writer = MetricsWriter(workdir, config, is_main=main)
    eval_hook = make_eval_hook(config, stats, tokenizer)
    step_flops, peak = flops.train_step_flops(config), config.train.peak_tflops
    bar = tqdm(total=config.train.steps, initial=start, disable=not progress or not main, dynamic_ncols=True,
               desc="train")
    t = config.train
    metrics, last = {}, {}
    t0, s0, step = time.time(), start, start

    def check_halted():
        """At a sync point: stop with a checkpoint if the device state halted on non-finite steps."""
        if metrics and float(metrics["halted"]):
            at = int(state.step)
            ckpt.save(at, state, stats, data_now(), force=True)
            raise NonFiniteError(
                f"{t.max_nonfinite} consecutive steps had non-finite loss or gradients (up to step {at}; params "
                f"were left unchanged on each). Checkpoint saved at step {at}. Check the data for NaN/inf, or "
                "lower config.train.lr.")

    try:
        while step < t.steps:
            try:
                batch = next(batches)
            except DatasetError:     # data.bad_records='fail': keep the last good step, then stop
                if step > start:
                    ckpt.save(step, state, stats, data_now(), force=True)
                raise
            state, metrics = trainer.step(state, trainer.global_batch(batch))
            step += 1
            bar.update(1)
            stopping = stop is not None and stop.received
            log_now, save_now = is_due(step, t.log_every, t.steps), is_due(step, t.ckpt_every)
            eval_now = is_due(step, t.eval_every)
            if log_now or save_now or eval_now or stopping:
                check_halted()    # the only host reads of device values are here, where we sync anyway
            if log_now:
                last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                last["steps_per_s"] = (step - s0) / max(time.time() - t0, 1e-9)
                last["samples_per_s"] = last["steps_per_s"] * t.global_batch
                if peak:
                    last["mfu"] = step_flops * last["steps_per_s"] / (peak * 1e12 * jax.device_count())
                t0, s0 = time.time(), step
                bar.set_postfix(loss=f"{last['loss']:.4f}", rate=f"{last['steps_per_s']:.2f}/s")
                writer.write(step, {**{f"train/{k}": v for k, v in last.items()}, **skip_counts()})
            if save_now:
                ckpt.save(step, state, stats, data_now())
            if eval_now:
                params = _gathered_params(state, step)
                if eval_hook is not None:   # process 0 only
                    scores = eval_hook(params, step)
                    bar.write(f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
                    writer.write(step, scores)
                parallel.barrier(f"eval {step}")  # the others wait here, not inside a timed-out collective
            if stopping:
                logging.warning("%s received: saving step %d and exiting", stop.received, step)
                break
        check_halted()
        ckpt.save(step, state, stats, data_now(), force=True)
    except BaseException:
        _close_after_error(ckpt, bar, writer)
        raise
    ckpt.close()              # waits for the last save: its failure is this run's error
    bar.close()
    writer.close()
    last["step"] = step
    return state, last

"""Train state, optimizer and the sharded train step (DESIGN §3).

The step is one `jax.jit` with explicit in/out shardings and a donated state (= pjit): FSDP comes
from the parameter shardings (geovla_jax.parallel), mixed precision from the modules' compute dtype
(bf16) over float32 master params. A step whose loss or gradients are not finite is not applied:
the params and optimizer state pass through unchanged and a counter rises, so one bad batch cannot
destroy a run, while a run that keeps producing them stops (see train.py).
"""

from __future__ import annotations

import re
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from geovla_jax import parallel
from geovla_jax.data import point_maps
from geovla_jax.models.geovla import GeoVLA, compute_loss, init_params


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array
    nonfinite_steps: jax.Array        # consecutive skipped steps
    nonfinite_total: jax.Array        # all skipped steps


def frozen_prefixes(config) -> tuple:
    """Parameter path prefixes that the config freezes (vision backbones and/or the LLM)."""
    v = config.model.vlm
    out = []
    if v.freeze_vision:
        out += ["params/vlm/dino", "params/vlm/siglip"]
    if v.freeze_llm:
        out += ["params/vlm/llm"]
    return tuple(out)


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def trainable_mask(params, config):
    """Pytree of bools: False for frozen parameters."""
    prefixes = frozen_prefixes(config)
    return jax.tree_util.tree_map_with_path(
        lambda p, _: not any(re.match(re.escape(pre), _path_str(p)) for pre in prefixes), params)


def make_optimizer(config, params):
    """AdamW with constant lr and global-norm clipping; frozen params get no update (and no moments)."""
    t = config.train
    adamw = optax.chain(optax.clip_by_global_norm(t.grad_clip),
                        optax.adamw(t.lr, b1=0.9, b2=0.999, eps=1e-8, weight_decay=t.weight_decay))
    if not frozen_prefixes(config):
        return adamw
    mask = trainable_mask(params, config)
    labels = jax.tree.map(lambda m: "train" if m else "frozen", mask)
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


def model_batch(config, batch):
    """The batch the model reads: raw depth fields become point maps here, inside the jitted step.

    Sources that skip the point map on the host (`data.points_in_pipeline = False`, in-memory episodes)
    send depth/intrinsics/extrinsics/ee_pos/ee_rot; the accelerator back-projects them in the step.
    """
    if any(k in batch for k in point_maps.RAW_KEYS):
        return point_maps.points_on_device(batch, config)
    return batch


def create_train_state(config, model: GeoVLA, batch, rng) -> TrainState:
    rng_init, rng_state = jax.random.split(rng)
    params = init_params(model, config, rng_init, model_batch(config, batch))
    opt_state = make_optimizer(config, params).init(params)
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero, params=params, opt_state=opt_state, rng=rng_state,
                      nonfinite_steps=zero, nonfinite_total=zero)


def _tree_all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def train_step(config, model: GeoVLA, state: TrainState, batch):
    """One optimizer step; returns (new_state, metrics). Pure: jit and shard it from outside."""
    rng, step_rng = jax.random.split(state.rng)
    step_rng = jax.random.fold_in(step_rng, state.step)
    mask = trainable_mask(state.params, config) if frozen_prefixes(config) else None

    def loss_fn(params):
        if mask is not None:  # no backward pass into frozen parts: their gradients are zeros XLA folds away
            params = jax.tree.map(lambda x, m: x if m else jax.lax.stop_gradient(x), params, mask)
        return compute_loss(model, params, model_batch(config, batch), step_rng, config)

    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    optimizer = make_optimizer(config, state.params)
    updates, new_opt = optimizer.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    finite = jnp.isfinite(loss) & _tree_all_finite(grads)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    new_state = state.replace(
        step=state.step + 1,
        params=keep(new_params, state.params),
        opt_state=keep(new_opt, state.opt_state),
        rng=rng,
        nonfinite_steps=jnp.where(finite, 0, state.nonfinite_steps + 1),
        nonfinite_total=state.nonfinite_total + (~finite).astype(jnp.int32),
    )
    metrics = dict(metrics, grad_norm=optax.global_norm(grads), lr=jnp.asarray(config.train.lr, jnp.float32),
                   finite=finite.astype(jnp.float32))
    return new_state, metrics


class Trainer:
    """Abstract shapes -> shardings -> jitted init and step, for one config on one mesh."""

    def __init__(self, config, mesh, example_batch):
        self.config = config
        self.mesh = mesh
        self.model = GeoVLA(config.model)
        parallel.check_batch_divisible(config.train.global_batch, mesh)
        self.batch_sharding = parallel.batch_sharding(mesh)
        abstract_batch = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((config.train.global_batch,) + x.shape[1:], x.dtype), example_batch)
        self.abstract_batch = abstract_batch
        # Only the batch's shapes matter for init; zeros inside the jit are dead code for XLA.
        zeros = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract_batch)
        init = lambda rng: create_train_state(config, self.model, zeros(), rng)
        self.abstract_state = jax.eval_shape(init, jax.random.PRNGKey(0))
        self.state_sharding = self._state_shardings(self.abstract_state)
        self._init = jax.jit(init, out_shardings=self.state_sharding)
        self.batch_shardings = jax.tree.map(lambda _: self.batch_sharding, abstract_batch)
        self._step = jax.jit(lambda s, b: train_step(config, self.model, s, b),
                             in_shardings=(self.state_sharding, self.batch_shardings),
                             out_shardings=(self.state_sharding, parallel.replicated(mesh)),
                             donate_argnums=(0,))
        self._executables = {}

    def _executable(self, name, jitted, *args):
        """Compile `jitted` for these arguments once, then wait for the other processes.

        Compiling ahead of the first call and meeting at a barrier keeps a slow compile on one
        host from tripping the collectives' timeout on the others (see `parallel.barrier`).
        """
        leaves, treedef = jax.tree_util.tree_flatten(args)
        # What jit would key its cache on: a restored state may differ from a fresh one in weak types.
        key = (name, treedef, tuple((x.shape, x.dtype, getattr(x, "weak_type", False), getattr(x, "sharding", None))
                           for x in leaves))
        if key not in self._executables:
            with parallel.activation_mesh(self.mesh):  # read while tracing
                self._executables[key] = jitted.lower(*args).compile()
            parallel.barrier(f"compiled {name}")
        return self._executables[key]

    def step(self, state, batch):
        """(new_state, metrics); the input state is donated."""
        return self._executable("train_step", self._step, state, batch)(state, batch)

    def lower(self, state, batch):
        """The step lowered for abstract (ShapeDtypeStruct) state and batch, e.g. for memory analysis."""
        with parallel.activation_mesh(self.mesh):
            return self._step.lower(state, batch)

    def _state_shardings(self, abstract_state):
        min_bytes = self.config.train.fsdp_min_bytes
        rep = parallel.replicated(self.mesh)
        return TrainState(
            step=rep,
            params=parallel.fsdp_shardings(abstract_state.params, self.mesh, min_bytes),
            opt_state=parallel.fsdp_shardings(abstract_state.opt_state, self.mesh, min_bytes),
            rng=rep, nonfinite_steps=rep, nonfinite_total=rep)

    def init_state(self, seed: int) -> TrainState:
        rng = jax.random.PRNGKey(seed)
        return self._executable("init", self._init, rng)(rng)

    def global_batch(self, local_batch):
        """Host-local numpy rows of this process -> global jax arrays sharded over the batch axes."""
        return jax.tree.map(
            lambda x, s: jax.make_array_from_process_local_data(self.batch_sharding, x, s.shape),
            local_batch, self.abstract_batch)

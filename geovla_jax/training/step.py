"""Train state, optimizer and the sharded train step (DESIGN §3).

The step is one `jax.jit` with explicit in/out shardings and a donated state (= pjit): FSDP comes
from the parameter shardings (geovla_jax.shared.parallel), mixed precision from the modules' compute dtype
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

from geovla_jax.shared import parallel, transforms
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


def create_train_state(config, model: GeoVLA, batch, rng, optimizer=None, vlm_params=None) -> TrainState:
    """A fresh train state from a batch of the batch form (batch.py; only its shapes matter); `vlm_params`
    (e.g. OpenVLA weights) replaces the VLM's random init.

    Under jit the replaced random init is dead code, so XLA never computes it.
    """
    rng_init, rng_state = jax.random.split(rng)
    params = init_params(model, config, rng_init, transforms.model_inputs(batch, config))
    if vlm_params is not None:
        params = {**params, "params": {**params["params"], "vlm": vlm_params}}
    optimizer = make_optimizer(config, params) if optimizer is None else optimizer
    opt_state = optimizer.init(params)
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero, params=params, opt_state=opt_state, rng=rng_state,
                      nonfinite_steps=zero, nonfinite_total=zero)


def _tree_all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def train_step(config, model: GeoVLA, optimizer, state: TrainState, batch):
    """One optimizer step on a batch of the batch form (batch.py); returns (new_state, metrics). Pure: jit
    and shard it from outside.

    Once `train.max_nonfinite` consecutive steps were non-finite the state is *halted*: later steps
    return it unchanged (step counter included), so the loop can read the flag only when it syncs
    anyway (logging, checkpoints) and still save exactly the state at which training went wrong.
    """
    halted = state.nonfinite_steps >= config.train.max_nonfinite
    rng, step_rng = jax.random.split(state.rng)
    step_rng = jax.random.fold_in(step_rng, state.step)
    mask = trainable_mask(state.params, config) if frozen_prefixes(config) else None
    inputs = transforms.model_inputs(batch, config)     # the point map, made here from the batch's depth

    def loss_fn(params):
        if mask is not None:  # no backward pass into frozen parts: their gradients are zeros XLA folds away
            params = jax.tree.map(lambda x, m: x if m else jax.lax.stop_gradient(x), params, mask)
        return compute_loss(model, params, inputs, step_rng, config)

    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, new_opt = optimizer.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    finite = jnp.isfinite(loss) & _tree_all_finite(grads)
    apply = finite & ~halted
    keep = lambda new, old, cond: jax.tree.map(lambda a, b: jnp.where(cond, a, b), new, old)
    nonfinite_steps = jnp.where(halted, state.nonfinite_steps, jnp.where(finite, 0, state.nonfinite_steps + 1))
    new_state = state.replace(
        step=state.step + (~halted).astype(jnp.int32),
        params=keep(new_params, state.params, apply),
        opt_state=keep(new_opt, state.opt_state, apply),
        rng=keep(rng, state.rng, ~halted),
        nonfinite_steps=nonfinite_steps,
        nonfinite_total=state.nonfinite_total + (~finite & ~halted).astype(jnp.int32),
    )
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads), lr=jnp.asarray(config.train.lr, jnp.float32),
                   finite=finite.astype(jnp.float32), nonfinite_total=new_state.nonfinite_total,
                   halted=(nonfinite_steps >= config.train.max_nonfinite).astype(jnp.float32))
    return new_state, metrics


class Trainer:
    """Abstract shapes -> shardings -> compiled init and step, for one config on one mesh.

    Each program is lowered from abstract arguments (shapes, dtypes, shardings) and compiled once, the
    first time it is needed; the processes then meet at a barrier of the coordination service before
    any collective runs, so a host that compiles minutes later does not trip the collectives' timeout.
    Calls go straight to the compiled executable (no jit dispatch, no per-step cache-key work).
    """

    def __init__(self, config, mesh, example_batch):
        self.config = config
        self.mesh = mesh
        self.model = GeoVLA(config.model)
        parallel.check_batch_divisible(config.train.global_batch, mesh)
        self.batch_sharding = parallel.batch_sharding(mesh)
        self.abstract_batch = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((config.train.global_batch,) + x.shape[1:], x.dtype,
                                           sharding=self.batch_sharding), example_batch)
        # Only the batch's shapes matter for init; zeros inside the jit are dead code for XLA.
        zeros = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.abstract_batch)
        abstract_params = jax.eval_shape(
            lambda rng: init_params(self.model, config, rng, transforms.model_inputs(zeros(), config)),
            jax.random.PRNGKey(0))
        self.optimizer = make_optimizer(config, abstract_params)   # built once, used by init and step
        init = lambda rng, vlm=None: create_train_state(config, self.model, zeros(), rng, self.optimizer, vlm)
        self.abstract_state = jax.eval_shape(init, jax.random.PRNGKey(0))
        self.state_sharding = self._state_shardings(self.abstract_state)
        self.abstract_state = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                           self.abstract_state, self.state_sharding)
        rep = parallel.replicated(mesh)
        self._jitted = {
            "init": jax.jit(init, out_shardings=self.state_sharding),
            "init_from_vlm": jax.jit(init, out_shardings=self.state_sharding, donate_argnums=(1,)),
            "train_step": jax.jit(lambda s, b: train_step(config, self.model, self.optimizer, s, b),
                                  in_shardings=(self.state_sharding, jax.tree.map(lambda _: self.batch_sharding,
                                                                                 self.abstract_batch)),
                                  out_shardings=(self.state_sharding, rep), donate_argnums=(0,)),
        }
        self._compiled = {}

    @property
    def abstract_vlm(self):
        """ShapeDtypeStructs (with shardings) of the VLM params subtree: what an OpenVLA load must fill."""
        return self.abstract_state.params["params"]["vlm"]

    def compiled(self, name: str, *abstract_args):
        """The compiled program `name` ('init', 'init_from_vlm', 'train_step'), compiled once."""
        if name not in self._compiled:
            with parallel.activation_mesh(self.mesh):  # read while tracing
                self._compiled[name] = self._jitted[name].lower(*abstract_args).compile()
            parallel.barrier(f"compiled {name}")
        return self._compiled[name]

    def step(self, state, batch):
        """(new_state, metrics); the input state is donated."""
        step = self._compiled.get("train_step") or self.compiled("train_step", self.abstract_state,
                                                                 self.abstract_batch)
        return step(state, batch)

    def lower(self, state, batch):
        """The step lowered for abstract (ShapeDtypeStruct) state and batch, e.g. for memory analysis."""
        with parallel.activation_mesh(self.mesh):
            return self._jitted["train_step"].lower(state, batch)

    def _state_shardings(self, abstract_state):
        min_bytes = self.config.train.fsdp_min_bytes
        rep = parallel.replicated(self.mesh)
        return TrainState(
            step=rep,
            params=parallel.fsdp_shardings(abstract_state.params, self.mesh, min_bytes),
            opt_state=parallel.fsdp_shardings(abstract_state.opt_state, self.mesh, min_bytes),
            rng=rep, nonfinite_steps=rep, nonfinite_total=rep)

    def init_state(self, seed: int, vlm_params=None) -> TrainState:
        """A fresh state; `vlm_params` (global arrays on `abstract_vlm`'s shardings, donated) fill the VLM."""
        rng = jax.random.PRNGKey(seed)
        abstract_rng = jax.ShapeDtypeStruct(rng.shape, rng.dtype)
        if vlm_params is None:
            return self.compiled("init", abstract_rng)(rng)
        return self.compiled("init_from_vlm", abstract_rng, self.abstract_vlm)(rng, vlm_params)

    def global_batch(self, local_batch):
        """Host-local numpy rows of this process -> global jax arrays sharded over the batch axes."""
        return jax.tree.map(
            lambda x, s: jax.make_array_from_process_local_data(self.batch_sharding, x, s.shape),
            local_batch, self.abstract_batch)

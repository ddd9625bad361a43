"""One optimizer step: batch -> loss -> gradients -> AdamW update, as a pure function of (state, batch).

Jitted and sharded from outside (training/trainer.py): FSDP comes from the state's shardings, mixed
precision from the modules' compute dtype (bf16) over float32 master params. A step whose loss or
gradients are not finite is not applied: params and optimizer state pass through unchanged and a
counter rises, so one bad batch cannot destroy a run, while a run that keeps producing them stops.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from geovla_jax.models.geovla import GeoVLA, compute_loss
from geovla_jax.shared import transforms
from geovla_jax.training.optimizer import frozen_prefixes, has_schedule, learning_rate, trainable_mask
from geovla_jax.training.state import TrainState


def _tree_all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def train_step(config, model: GeoVLA, optimizer, state: TrainState, batch):
    """One optimizer step on a batch of the batch form (shared/batch.py); returns (new_state, metrics).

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
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads), finite=finite.astype(jnp.float32),
                   nonfinite_total=new_state.nonfinite_total,
                   halted=(nonfinite_steps >= config.train.max_nonfinite).astype(jnp.float32))
    if has_schedule(config):     # the lr this step applied; a constant one is in the config, not the logs
        metrics["lr"] = jnp.asarray(learning_rate(config)(state.step), jnp.float32)
    return new_state, metrics

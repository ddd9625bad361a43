"""The train state: what a step reads and writes, what a checkpoint holds, and where it lives on the mesh.

One pytree (params, optimizer moments, rng, the non-finite counters) so that the step is a pure function
state -> state, orbax saves and restores it whole, and its shardings come from one call of the FSDP rule
(shared/parallel.py: arrays of at least `train.fsdp_min_bytes` split along their largest divisible axis,
everything smaller -- the step counter, the key, the counters -- replicated).
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from geovla_jax.models.geovla import init_params
from geovla_jax.shared import parallel, transforms
from geovla_jax.training.optimizer import make_optimizer


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array
    nonfinite_steps: jax.Array        # consecutive skipped steps
    nonfinite_total: jax.Array        # all skipped steps


def create_train_state(config, model, batch, rng, optimizer=None, vlm_params=None) -> TrainState:
    """A fresh train state from a batch of the batch form (shared/batch.py; only its shapes matter);
    `vlm_params` (e.g. OpenVLA weights) replaces the VLM's random init; `optimizer` defaults to the
    config's (training/optimizer.py).

    Under jit the replaced random init is dead code, so XLA never computes it.
    """
    rng_init, rng_state = jax.random.split(rng)
    params = init_params(model, config, rng_init, transforms.model_inputs(batch, config))
    if vlm_params is not None:
        params = {**params, "params": {**params["params"], "vlm": vlm_params}}
    optimizer = make_optimizer(config, params) if optimizer is None else optimizer
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero, params=params, opt_state=optimizer.init(params), rng=rng_state,
                      nonfinite_steps=zero, nonfinite_total=zero)


def state_shardings(abstract_state: TrainState, mesh, config) -> TrainState:
    """NamedShardings of every leaf of the state under the FSDP rule (one call: small leaves replicate)."""
    return parallel.fsdp_shardings(abstract_state, mesh, config.train.fsdp_min_bytes)

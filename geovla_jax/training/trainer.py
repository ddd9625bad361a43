"""Abstract shapes -> shardings -> compiled init and step, for one config on one mesh.

Each program is lowered from abstract arguments (shapes, dtypes, shardings: the batch's from the batch
form of shared/batch.py, the state's from `jax.eval_shape` of its init) and compiled once, before any
data is drawn; the processes then meet at a barrier of the coordination service before any
collective runs, so a host that compiles minutes later does not trip the collectives' timeout.
Calls go straight to the compiled executable (no jit dispatch, no per-step cache-key work).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from geovla_jax.models.geovla import GeoVLA, init_params
from geovla_jax.shared import compiling, parallel, transforms
from geovla_jax.shared.batch import check_batch, expected_shapes
from geovla_jax.training.optimizer import make_optimizer
from geovla_jax.training.state import TrainState, create_train_state, state_shardings
from geovla_jax.training.step import train_step


def abstract_batch(config, sharding=None) -> dict:
    """ShapeDtypeStructs of one global training batch of the batch form."""
    shapes = expected_shapes(config, config.train.global_batch, with_actions=True)
    return {k: jax.ShapeDtypeStruct(shape, jnp.dtype(dtype), sharding=sharding) for k, (shape, dtype) in shapes.items()}


class Trainer:
    """The compiled programs of a run: `init_state(seed)`, `step(state, batch)`, `global_batch(rows)`."""

    def __init__(self, config, mesh):
        self.config = config
        self.mesh = mesh
        self.model = GeoVLA(config.model)
        parallel.check_batch_divisible(config.train.global_batch, mesh)
        self.batch_sharding = parallel.batch_sharding(mesh)
        self.abstract_batch = abstract_batch(config, self.batch_sharding)
        # Only the batch's shapes matter for init; zeros inside the jit are dead code for XLA.
        zeros = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), self.abstract_batch)
        abstract_params = jax.eval_shape(
            lambda rng: init_params(self.model, config, rng, transforms.model_inputs(zeros(), config)),
            jax.random.PRNGKey(0))
        self.optimizer = make_optimizer(config, abstract_params)   # built once, used by init and step
        init = lambda rng, vlm=None: create_train_state(config, self.model, zeros(), rng, self.optimizer, vlm)
        abstract_state = jax.eval_shape(init, jax.random.PRNGKey(0))
        self.state_sharding: TrainState = state_shardings(abstract_state, mesh, config)
        self.abstract_state = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                           abstract_state, self.state_sharding)
        rep = parallel.replicated(mesh)
        batch_shardings = jax.tree.map(lambda _: self.batch_sharding, self.abstract_batch)
        self._jitted = {
            "init": compiling.jit(init, out_shardings=self.state_sharding),
            "init_from_vlm": compiling.jit(init, out_shardings=self.state_sharding, donate_argnums=(1,)),
            "train_step": compiling.jit(lambda s, b: train_step(config, self.model, self.optimizer, s, b),
                                  in_shardings=(self.state_sharding, batch_shardings),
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

    def init_state(self, seed: int, vlm_params=None) -> TrainState:
        """A fresh state; `vlm_params` (global arrays on `abstract_vlm`'s shardings, donated) fill the VLM."""
        rng = jax.random.PRNGKey(seed)
        abstract_rng = jax.ShapeDtypeStruct(rng.shape, rng.dtype)
        if vlm_params is None:
            return self.compiled("init", abstract_rng)(rng)
        return self.compiled("init_from_vlm", abstract_rng, self.abstract_vlm)(rng, vlm_params)

    def global_batch(self, local_batch):
        """Host-local numpy rows of this process -> global jax arrays sharded over the batch axes.

        Keys the batch form does not name (a source's `frame_id`, say) are dropped; a missing or
        mis-shaped key is a BatchError naming it, not a tree mismatch inside jax."""
        local = {k: local_batch[k] for k in self.abstract_batch if k in local_batch}
        check_batch(local, self.config, rows=self.config.train.global_batch // jax.process_count())
        return {k: jax.make_array_from_process_local_data(self.batch_sharding, local[k], s.shape)
                for k, s in self.abstract_batch.items()}

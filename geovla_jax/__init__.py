"""GeoVLA in JAX/Flax. The packages are the layers of the data flow, each importing only those below it
(tests/test_layers.py holds the rule; docs/architecture.md walks the flow):

  shared       what every layer uses: errors, the batch form, transforms, camera geometry, the device
               mesh, atomic file writes
  configs      ml_collections configs (paper | tiny | small | openvla)
  data         RLDS/TFDS -> batches: order, statistics, tf.data, tokenizer, in-memory and synthetic
  models       VLM (DINOv2 + SigLIP + Llama), PEN, MoE-DiT action expert, diffusion, GeoVLA's loss/sampler
  sim          LIBERO's 130 tasks in MJX: scenes, env, camera, predicates, expert, data generation
  checkpoints  OpenVLA weights in; GeoVLA's orbax steps out and back
  serving      the policy (inference form, jitted act), its HTTP server and numpy client, chunk strategies
  evaluation   batched closed-loop rollouts in the sim, success tables
  libero       LIBERO itself (robosuite, its own venv): demonstrations re-rendered with depth, evaluation
               through the policy server, and the one mapping of actions, state and frames
  training     train state, step, FLOPs, and the loop (which evaluates in training, so it sits on top)

The names most users want are importable from here: GeoVLAPolicy, PolicyClient, train, evaluate.
The import paths of the flat layout before these packages (geovla_jax.policy, .geometry, .diffusion,
.weights.openvla, .serve, .client, ...) stay importable as aliases of the modules that replaced them
(`_ALIASES` below): the same module object, not a copy, so code written against them keeps working.
"""

import importlib
import importlib.abc
import importlib.util
import sys

_PUBLIC = {
    "GeoVLAPolicy": ("geovla_jax.serving.policy", "GeoVLAPolicy"),
    "PolicyClient": ("geovla_jax.serving.client", "PolicyClient"),
    "train": ("geovla_jax.training.loop", "train"),
    "evaluate": ("geovla_jax.evaluation.suite_eval", "evaluate"),
}
__all__ = sorted(_PUBLIC)


_ALIASES = {
    "geovla_jax.policy": "geovla_jax.serving.policy",
    "geovla_jax.serve": "geovla_jax.serving.server",
    "geovla_jax.client": "geovla_jax.serving.client",
    "geovla_jax.strategies": "geovla_jax.serving.strategies",
    "geovla_jax.geometry": "geovla_jax.shared.geometry",
    "geovla_jax.transforms": "geovla_jax.shared.transforms",
    "geovla_jax.errors": "geovla_jax.shared.errors",
    "geovla_jax.parallel": "geovla_jax.shared.parallel",
    "geovla_jax.diffusion": "geovla_jax.models.diffusion",
    "geovla_jax.weights": "geovla_jax.checkpoints",
    "geovla_jax.weights.openvla": "geovla_jax.checkpoints.openvla",
    "geovla_jax.weights.sharded": "geovla_jax.checkpoints.sharded",
    "geovla_jax.weights.safetensors_io": "geovla_jax.checkpoints.safetensors_io",
    "geovla_jax.train_loop": "geovla_jax.training.loop",
}


class _AliasLoader(importlib.abc.Loader):
    """Loads an old path as the module that replaced it (imported once, under its new name)."""

    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module):
        pass   # already executed under its own name

    def get_code(self, fullname):   # `python -m geovla_jax.serve` runs the target's code as __main__
        return importlib.util.find_spec(self.target).loader.get_code(self.target)


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname not in _ALIASES:
            return None
        origin = importlib.util.find_spec(_ALIASES[fullname]).origin   # the file `python -m` names as argv[0]
        return importlib.util.spec_from_loader(fullname, _AliasLoader(_ALIASES[fullname]), origin=origin)


if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _AliasFinder())   # ahead of the path finder: an alias never loads a second copy


def __getattr__(name):
    # Lazy: `import geovla_jax` stays cheap (no JAX import), and `from geovla_jax import train` does not
    # drag the serving stack into a data-only process.
    if name in _PUBLIC:
        module, attr = _PUBLIC[name]
        return getattr(importlib.import_module(module), attr)
    if f"geovla_jax.{name}" in _ALIASES:   # `from geovla_jax import geometry` (an old path)
        return importlib.import_module(_ALIASES[f"geovla_jax.{name}"])
    raise AttributeError(f"module 'geovla_jax' has no attribute {name!r}")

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
  training     train state, step, FLOPs, and the loop (which evaluates in training, so it sits on top)

The names most users want are importable from here: GeoVLAPolicy, PolicyClient, train, evaluate.
"""

_PUBLIC = {
    "GeoVLAPolicy": ("geovla_jax.serving.policy", "GeoVLAPolicy"),
    "PolicyClient": ("geovla_jax.serving.client", "PolicyClient"),
    "train": ("geovla_jax.training.loop", "train"),
    "evaluate": ("geovla_jax.evaluation.suite_eval", "evaluate"),
}
__all__ = sorted(_PUBLIC)


def __getattr__(name):
    # Lazy: `import geovla_jax` stays cheap (no JAX import), and `from geovla_jax import train` does not
    # drag the serving stack into a data-only process.
    if name not in _PUBLIC:
        raise AttributeError(f"module 'geovla_jax' has no attribute {name!r}")
    import importlib

    module, attr = _PUBLIC[name]
    return getattr(importlib.import_module(module), attr)

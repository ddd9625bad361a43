"""`jax.jit` with the project's CPU compiler options, the one place every jitted program goes through.

Why: on XLA:CPU (jax 0.10) the fusion emitters roughly double compile time of our programs (the slim
train step 40 s -> 18 s without them, an MJX scene's step 48 s -> 22 s, on 2 cores) at the same or a
better run time, and they make MJX's body-by-body kinematics on a deep tree ~100x slower (docs/
architecture.md §8). The option is passed per compilation rather than through XLA_FLAGS, because
TensorFlow's own XLA parses XLA_FLAGS as well and aborts on a flag it does not know. On accelerators
nothing changes. The options are part of the persistent compilation cache's key, so programs compiled
with and without them never collide there.
"""

from __future__ import annotations

import jax

CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def jit(fn, **kwargs):
    """jax.jit(fn, **kwargs), adding CPU_OPTIONS to `compiler_options` when the default backend is CPU."""
    if jax.default_backend() == "cpu":
        options = dict(CPU_OPTIONS)
        options.update(kwargs.get("compiler_options") or {})
        kwargs["compiler_options"] = options
    return jax.jit(fn, **kwargs)

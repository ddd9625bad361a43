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


class _CpuJit:
    """A jitted function that compiles with CPU_OPTIONS when called at top level and traces as a plain
    jit inside another one (JAX accepts compiler options only on the outermost jit; there the outer
    program's options apply)."""

    def __init__(self, fn, kwargs):
        options = dict(CPU_OPTIONS)
        options.update(kwargs.get("compiler_options") or {})
        self._top = jax.jit(fn, **dict(kwargs, compiler_options=options))
        self._nested = jax.jit(fn, **{k: v for k, v in kwargs.items() if k != "compiler_options"})

    def __call__(self, *args, **kw):
        tracing = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kw)))
        return (self._nested if tracing else self._top)(*args, **kw)

    def lower(self, *args, **kw):
        return self._top.lower(*args, **kw)

    def __getattr__(self, name):
        return getattr(self._top, name)


def jit(fn, **kwargs):
    """jax.jit(fn, **kwargs), adding CPU_OPTIONS to `compiler_options` when the default backend is CPU."""
    if jax.default_backend() == "cpu":
        return _CpuJit(fn, kwargs)
    return jax.jit(fn, **kwargs)

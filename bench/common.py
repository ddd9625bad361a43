"""Shared pieces of the accelerator benchmarks: the environment line, the matmul peak, timing, budgets.

Every script prints one line saying where and with what it ran, so a number pasted into
BENCHMARKS.md carries its machine, date and versions. Importing this module (before jax) points JAX's
persistent compilation cache at /tmp, so a rerun on the same warm machine skips the compiles.
"""

import ast
import datetime
import math
import os
import statistics
import sys
import tempfile
import time

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "geovla_bench_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

SPEC_PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0}  # dense bf16 tensor-core peak (SXM)


def environment() -> str:
    import jax
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    return (f"date={datetime.date.today().isoformat()} device={kind} x{jax.device_count()} "
            f"backend={jax.default_backend()} jax={jax.__version__} python={sys.version.split()[0]}")


def spec_peak_tflops():
    import jax
    kind = getattr(jax.devices()[0], "device_kind", "")
    for name, peak in SPEC_PEAK_TFLOPS.items():
        if name in kind:
            return peak
    return None


def time_fn(fn, *args, warmup=2, iters=10):
    """Median wall seconds of one fn(*args) call, blocked on its outputs (latency), after `warmup` calls."""
    import jax
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_host(fn, warmup=3, iters=10):
    """Median wall seconds of fn() (a host-side call that returns numpy, e.g. policy.act), after warm-up:
    the first calls compile and fill caches, and one slow call must not move the figure."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _chain_seconds(n, chain, dtype, iters):
    """Median seconds of one jitted chain of `chain` dependent [n, n] @ [n, n] products (bf16 out).

    A fori_loop with a carried product: XLA can neither reassociate nor share work between the steps."""
    import jax
    import jax.numpy as jnp
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32).astype(dtype)
    b = (jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32) / n ** 0.5).astype(dtype)
    run = jax.jit(lambda a, b: jax.lax.fori_loop(0, chain, lambda i, x: jnp.dot(x, b, preferred_element_type=dtype), a))
    return time_fn(run, a, b, warmup=2, iters=iters)


def matmul_probe(sizes=(8192, 12288, 16384), chains=(4, 16), dtype="bfloat16", iters=5, verbose=True):
    """Sustained dense matmul TFLOP/s on this device: the best over square sizes n of the *marginal* rate,
    2 n^3 (chains[1] - chains[0]) / (time difference), so dispatch, launch and the host round trip cancel
    and only device work is timed. Returns (best TFLOP/s, {n: TFLOP/s})."""
    rates = {}
    for n in sizes:
        t_short, t_long = (_chain_seconds(n, c, dtype, iters) for c in chains)
        rates[n] = 2 * n ** 3 * (chains[1] - chains[0]) / max(t_long - t_short, 1e-9) / 1e12
        if verbose:
            print(f"  matmul probe {n}^3 {dtype}: {rates[n]:.0f} TFLOP/s ({chains[0]} products "
                  f"{t_short * 1e3:.2f} ms, {chains[1]} products {t_long * 1e3:.2f} ms)", flush=True)
    return max(rates.values()), rates


def measured_matmul_tflops(**kwargs):
    """The card's reachable dense bf16 peak (see matmul_probe)."""
    return matmul_probe(**kwargs)[0]


class Budget:
    """A wall-clock budget for a sweep: rows that would start after it are skipped (and say so), so a run
    under a device time limit prints what it measured instead of being killed mid-row."""

    def __init__(self, seconds: float):
        self.deadline = time.perf_counter() + seconds

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def spent(self) -> bool:
        return self.left() <= 0


def parse_overrides(text: str) -> dict:
    """'a.b=1:c=xla' -> {'a.b': 1, 'c': 'xla'} (values as Python literals where they parse, else strings)."""
    out = {}
    for item in filter(None, text.split(":")):
        if "=" not in item:
            raise SystemExit(f"override {item!r} is not key=value")
        key, value = item.split("=", 1)
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def random_tree(abstract, seed: int = 0, scale: float = 0.02, dtype=None, zeros: bool = False, shardings=None):
    """Arrays shaped like a tree of ShapeDtypeStructs: floats spread over [-scale, scale] (or zeros), ints 0.

    Why: jitting a 7B model's own init compiles the whole model's init program (about 80 s on an
    H100 before the first number); a program of plain random fills compiles in seconds, and timings
    do not depend on the weights' values.
    """
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree.flatten(abstract)

    def make():
        out = []
        for i, leaf in enumerate(leaves):
            floating = jnp.issubdtype(leaf.dtype, jnp.floating)
            dt = jnp.dtype(dtype) if dtype is not None and floating else leaf.dtype
            if zeros or not floating:
                out.append(jnp.zeros(leaf.shape, dt))
            else:
                # a cheap hash-like pattern, not threefry: hundreds of RNG calls compile slowly
                n = jax.lax.iota(jnp.float32, math.prod(leaf.shape)).reshape(leaf.shape)
                out.append((scale * jnp.sin(n * 12.9898 + (seed * 7919 + i) * 78.233)).astype(dt))
        return jax.tree.unflatten(treedef, out)

    return jax.jit(make, out_shardings=shardings)()


def random_params(config, dtype=None):
    """Random-valued GeoVLA params of `config` (shapes from eval_shape of the model's init), for timing."""
    import jax
    import jax.numpy as jnp

    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.models.geovla import GeoVLA, init_params
    from geovla_jax.shared.transforms import model_inputs

    model = GeoVLA(config.model)
    example = {k: jnp.asarray(v) for k, v in model_inputs(synthetic_batch(config, 1), config).items()}
    abstract = jax.eval_shape(lambda r: init_params(model, config, r, example), jax.random.PRNGKey(0))
    return random_tree(abstract, dtype=dtype)


def random_train_state(trainer, seed: int = 0):
    """A TrainState for timing: random params, zero optimizer moments and counters, on the state shardings."""
    abstract, shardings = trainer.abstract_state, trainer.state_sharding
    params = random_tree(abstract.params, seed, shardings=shardings.params)
    rest = {k: random_tree(getattr(abstract, k), zeros=True, shardings=getattr(shardings, k))
            for k in ("step", "opt_state", "rng", "nonfinite_steps", "nonfinite_total")}
    return abstract.replace(params=params, **rest)


def peak_memory_gib():
    import jax
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use", 0) / 2 ** 30


def dtype_summary(tree) -> str:
    """'bfloat16 8.70B, float32 0.01B': parameter counts per dtype of a pytree."""
    import jax
    counts = {}
    for x in jax.tree.leaves(tree):
        counts[str(x.dtype)] = counts.get(str(x.dtype), 0) + math.prod(x.shape)
    return ", ".join(f"{k} {v / 1e9:.2f}B" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))

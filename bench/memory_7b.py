"""Compile the paper's 7B GeoVLA train step for an N-device FSDP mesh and print per-device memory.

  python bench/memory_7b.py [--devices=8] [--per_device_batch=32] [--variant=paper]

Nothing is allocated: parameters, optimizer state and the batch are abstract (jax.ShapeDtypeStruct),
the step is lowered and compiled for N fake CPU devices, and XLA's memory analysis is printed. The
paper's target is 8 GPUs of 80 GB: the step must fit with room for the allocator.
"""

import argparse
import os
import sys
import time



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--devices", type=int, default=8)
    ap.add_argument("--per_device_batch", type=int, default=32)
    ap.add_argument("--variant", default="paper")
    ap.add_argument("--llm_layers", type=int, default=0, help="override LLM depth (0 = config)")
    args = ap.parse_args()
    if "jax" not in sys.modules and not os.environ.get("BENCH_KEEP_PLATFORM"):
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={args.devices}")
    import jax
    import numpy as np
    from geovla_jax.configs import libero
    from geovla_jax.shared import parallel
    from geovla_jax.training.trainer import Trainer

    config = libero.get_config(args.variant)
    config.model.vlm.checkpoint = "none"
    if args.llm_layers:
        config.model.vlm.llm.depth = args.llm_layers
    n = args.devices
    config.train.global_batch = args.per_device_batch * n
    config.train.mesh.data, config.train.mesh.fsdp = 1, n
    devices = jax.devices()[:n]
    if len(devices) < n:
        raise SystemExit(f"need {n} devices, have {len(devices)}")
    mesh = parallel.make_mesh(config.train.mesh, devices)
    t0 = time.time()
    trainer = Trainer(config, mesh)
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(trainer.abstract_state.params))
    lowered = trainer.lower(trainer.abstract_state, trainer.abstract_batch)   # shapes with shardings
    t_lower = time.time() - t0
    compiled = lowered.compile()
    t_compile = time.time() - t0 - t_lower
    mem = compiled.memory_analysis()
    gib = 2 ** 30
    print(f"config={args.variant} params={params / 1e9:.3f}B devices={n} per_device_batch={args.per_device_batch} "
          f"global_batch={config.train.global_batch} backend={jax.default_backend()} jax={jax.__version__}")
    print(f"lower {t_lower:.1f}s compile {t_compile:.1f}s")
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes",
              "generated_code_size_in_bytes")
    for f in fields:
        print(f"  {f:32s} {getattr(mem, f, 0) / gib:8.2f} GiB")
    # Live at the peak: the inputs (state + batch), the outputs not aliased to donated inputs, and XLA's
    # temporaries. (The CPU backend's own peak_memory_in_bytes counts the arguments only.)
    peak = (mem.argument_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes
            + mem.temp_size_in_bytes)
    print(f"per-device peak estimate: {peak / gib:.2f} GiB ({peak / 1e9:.2f} GB); "
          f"fits 80 GB: {peak < 80e9}; within the 70 GB goal: {peak < 70e9}")


if __name__ == "__main__":
    main()

"""Subprocess worker: run a few GeoVLA train steps on a given mesh and save losses and params.

Fake CPU devices must be configured before JAX starts, hence a separate process:
  XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/workers/sharded_steps.py \
      --out=DIR --runs="8:2,4 1:1,1" [--process_id=0 --num_processes=2 --port=P --stagger_s=S]
Each run "N:data,fsdp" uses the first N devices on a data x fsdp mesh and writes DIR/run<i>.npz.
Every process feeds its own rows of the same global batch, so runs on different meshes or process
counts see identical data and must produce identical results.
"""

import argparse
import json
import os
import time



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--runs", default="0:1,-1")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--process_id", type=int, default=0)
    ap.add_argument("--num_processes", type=int, default=1)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--stagger_s", type=float, default=0.0, help="process i starts each run i*stagger_s late")
    args = ap.parse_args()

    import jax
    if args.num_processes > 1:
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{args.port}",
                                   num_processes=args.num_processes, process_id=args.process_id)
    import numpy as np
    from jax.experimental import multihost_utils
    from geovla_jax.shared import parallel
    from geovla_jax.data.synthetic import synthetic_batch
    from geovla_jax.training.trainer import Trainer
    from tiny_slim import slim_tiny_config   # tests/ is on PYTHONPATH (the launching test sets it)

    config = slim_tiny_config()                  # these steps compile four times across processes
    config.model.vlm.llm.vocab_size = 16384      # embedding = 16384 x 64 x 4 B = 4 MiB: sharded by the rule
    config.train.global_batch = 8
    rows = config.train.global_batch // jax.process_count()
    lo = jax.process_index() * rows
    local = lambda step: {k: v[lo:lo + rows] for k, v in synthetic_batch(config, config.train.global_batch,
                                                                          seed=step).items()}
    name = lambda path: "/".join(str(getattr(k, "key", k)) for k in path)
    for i, run in enumerate(args.runs.split()):
        n, mesh_shape = run.split(":")
        config.train.mesh.data, config.train.mesh.fsdp = (int(v) for v in mesh_shape.split(","))
        devices = jax.devices()[:int(n)] if int(n) else jax.devices()
        mesh = parallel.make_mesh(config.train.mesh, devices)
        time.sleep(args.stagger_s * jax.process_index())  # a host that compiles late (CPU collectives wait 30 s)
        trainer = Trainer(config, mesh)
        state = trainer.init_state(seed=0)
        losses = []
        for step in range(args.steps):
            state, metrics = trainer.step(state, trainer.global_batch(local(step)))
            losses.append(float(metrics["loss"]))
        leaves = jax.tree_util.tree_flatten_with_path(state.params)[0]
        parallel.barrier(f"gather run {i}")  # the gather compiles too; meet before its collective
        gathered = multihost_utils.process_allgather(state.params, tiled=True)
        flat = {name(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(gathered)[0]}
        if jax.process_index() == 0:
            out = os.path.join(args.out, f"run{i}")
            np.savez(out + ".npz", losses=np.asarray(losses), **{f"p:{k}": v for k, v in flat.items()})
            with open(out + ".json", "w") as f:
                json.dump({"specs": {name(p): str(v.sharding.spec) for p, v in leaves},
                           "nbytes": {k: int(v.nbytes) for k, v in flat.items()},
                           "devices": int(mesh.devices.size)}, f)


if __name__ == "__main__":
    main()

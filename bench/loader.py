"""Frames/s of the whole RLDS input pipeline on this machine (goal: >= 300 frames/s at 224 px).

Writes a geovla-RLDS dataset of textured 224 px frames (JPEG RGB, float32 depth) once, then times
`train_batches.make_train_iterator` batches after a warm-up. The loader ships the batch form (batch.py:
depth sampled at the PEN's grid, no point map); mode `device` adds what the train step does with it
first, `transforms.model_inputs` (the point map) jitted on this CPU. Prints the setup and one line per
mode: wall-clock frames/s and CPU-ms per frame (process CPU time, all threads; steadier than frames/s
when other jobs share the cores). The timed stretch should span a few shuffle blocks (`--batches` x
`--batch` >> `--shuffle-buffer`), since the next block is read while the current one is drawn. Mode
`resume` times the first batch at step 0 and at `--resume-step` (the data order is a pure function of
the step: both read one block).

  python bench/loader.py [--episodes 40 --steps 50 --batch 32 --batches 640 --size 224 --dir /tmp/geovla_bench]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


from geovla_jax.data import toy_episodes  # noqa: E402


def textured_episode(index: int, steps: int, size: int) -> dict:
    """A toy episode with photo-like images (gradients + noise, so JPEG costs what a camera frame costs)."""
    ep = toy_episodes.make_episode(index, steps, size=size)
    rng = np.random.default_rng(index)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    base = np.stack([xx, yy, (xx + yy) / 2], -1) * (255.0 / size)
    noise = rng.normal(0, 12, (steps, size, size, 3))
    ep["steps"]["observation"]["image"] = np.clip(base[None] + noise, 0, 255).astype(np.uint8)
    depth = 0.8 + 0.3 * (yy / size) + rng.normal(0, 0.002, (steps, size, size))
    ep["steps"]["observation"]["depth"] = depth.astype(np.float32)
    return ep


def ensure_dataset(root: str, episodes: int, steps: int, size: int, depth_encoding: str) -> str:
    from geovla_jax.data import rlds_writer

    name = f"bench{size}_{episodes}x{steps}_{depth_encoding}"
    if not os.path.isdir(os.path.join(root, name)):
        rlds_writer.write_rlds_dataset((textured_episode(i, steps, size) for i in range(episodes)), data_dir=root,
                                       name=name, image_shape=(size, size, 3), depth_shape=(size, size),
                                       depth_encoding=depth_encoding)
    return name


def first_batch_s(config, start_step: int) -> float:
    """Seconds from building the iterator at `start_step` to its first batch (statistics cached)."""
    from geovla_jax.data import train_batches

    start = time.perf_counter()
    next(train_batches.make_train_iterator(config, seed=0, process_index=0, process_count=1, start_step=start_step))
    return time.perf_counter() - start


def measure(config, batches: int, on_device: bool):
    import jax

    from geovla_jax.shared import transforms
    from geovla_jax.data import train_batches

    it = train_batches.make_train_iterator(config, seed=0, process_index=0, process_count=1)
    to_points = jax.jit(lambda b: transforms.model_inputs(b, config)) if on_device else None

    def step():
        batch = next(it)
        if to_points is not None:
            jax.block_until_ready(to_points({k: batch[k] for k in transforms.GEOMETRY_KEYS}))
        return len(batch["image"])

    for _ in range(5):      # warm-up: reads the first shuffle block, autotunes, compiles
        step()
    start, cpu, frames = time.perf_counter(), time.process_time(), 0
    for _ in range(batches):
        frames += step()
    return frames / (time.perf_counter() - start), 1000 * (time.process_time() - cpu) / frames


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--batches", type=int, default=640)   # 20,480 frames: two shuffle blocks at the default 10k
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--dir", default="/tmp/geovla_bench")
    parser.add_argument("--modes", default="pipeline,device", help="pipeline, device, resume")
    parser.add_argument("--shuffle-buffer", type=int, default=0, help="frames per shuffle block (0: the config's)")
    parser.add_argument("--resume-step", type=int, default=100_000)
    parser.add_argument("--depth-encoding", default="bytes", choices=("bytes", "zlib", "none"))
    args = parser.parse_args()
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import tensorflow as tf

    from geovla_jax.configs import libero

    name = ensure_dataset(args.dir, args.episodes, args.steps, args.size, args.depth_encoding)
    config = libero.get_config("paper")
    config.data.source, config.data.data_dir, config.data.datasets = "rlds", args.dir, ((name, 1.0),)
    config.train.global_batch = args.batch
    config.data.shuffle_buffer = args.shuffle_buffer or config.data.shuffle_buffer
    print(f"setup: {os.cpu_count()} CPU cores (shared), tf {tf.__version__}, dataset {args.episodes} episodes x "
          f"{args.steps} steps at {args.size} px (JPEG RGB, float32 depth as {args.depth_encoding}), image {config.model.vlm.image_size} px, "
          f"point map {config.model.pen.map_size} px, batch {args.batch}, shuffle buffer "
          f"{config.data.shuffle_buffer}, {args.batches} timed batches after 5 warm-up")
    for mode in args.modes.split(","):
        if mode == "resume":
            first_batch_s(config, 0)      # statistics and index computed and cached
            zero, late = first_batch_s(config, 0), first_batch_s(config, args.resume_step)
            print(f"first batch at step 0: {zero:.1f} s, at step {args.resume_step}: {late:.1f} s (a replay would "
                  f"read {args.resume_step * args.batch:,} frames first)")
            continue
        rate, cpu_ms = measure(config, args.batches, on_device=mode == "device")
        what = "loader (batch form, depth)" if mode == "pipeline" else "loader + the step's point map (jax CPU)"
        import resource
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"{what:40s}: {rate:7.1f} frames/s, {cpu_ms:.2f} CPU-ms per frame (all threads), "
              f"peak RSS so far {peak:.1f} GiB")


if __name__ == "__main__":
    main()

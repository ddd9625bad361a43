"""Generate expert demonstrations of a suite as an RLDS TFDS dataset (geovla RLDS format).

    python -m geovla_jax.sim.tools.generate --suite=libero_spatial --episodes_per_task=50 --out=/data/tfds

Writes dataset `--name` (default: the suite name) under `--out`, readable by `geovla_jax.data.train_batches`
with `config.data.data_dir=OUT` and `config.data.datasets=(("<name>", 1.0),)`. Worlds are stepped in
batches of `--batch` (task, init) pairs of one LIBERO scene each (a scene is one compiled model);
episode k of a task uses initial state k % 50 (LIBERO's 50 fixed states) with fresh expert noise.
Instructions are LIBERO's. Only successful expert episodes are written (LIBERO's demonstrations
are successful ones too); each ends at the first step where the goal holds.
"""

from __future__ import annotations

import jax
import numpy as np
from absl import app, flags
from tqdm import tqdm

from geovla_jax.data import rlds_writer
from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert, suites

OBS_KEYS = ("image", "depth", "camera_intrinsics", "camera_extrinsics", "state")


def episodes_from_rollout(env, out, task_ids, init_ids):
    """Split a batched expert rollout into per-episode dicts (successful worlds only)."""
    obs, actions = out["observations"], out["actions"]
    for w, (task, init) in enumerate(zip(task_ids, init_ids)):
        if not out["success"][w]:
            continue
        length = int(out["length"][w])
        steps_obs = {k: np.stack([obs[t][k][w] for t in range(length)]) for k in OBS_KEYS}
        yield {
            "steps": {"observation": steps_obs, "action": actions[:length, w].astype(np.float32),
                      "language_instruction": env.tasks[int(task)].instruction},
            "episode_metadata": {"task_id": int(task), "init_id": int(init), "suite": env.suite, "success": True},
        }


def expert_episodes(suite: str, episodes_per_task: int, *, image_size: int = 224, batch: int = 8, seed: int = 0,
                    task_ids=None, variation=None, progress: bool = True, counts: dict | None = None, env=None,
                    robot: str = "hand"):
    """Roll out the expert on every (task, episode) in batches; yields the successful episodes as dicts.

    `counts` (optional) is updated with how many were attempted and kept. The dicts are what
    `rlds_writer.write_rlds_dataset` and `data.in_memory.EpisodeSource` read.
    """
    env = env or sim_env.make_env(suite, image_size=image_size, robot=robot)
    tasks = range(len(env.tasks)) if task_ids is None else task_ids
    pairs = suites.episode_pairs(tasks, episodes_per_task)
    if not pairs:
        raise ValueError("generate: nothing to do (no tasks or episodes_per_task=0)")
    counts = {} if counts is None else counts
    counts.setdefault("attempted", 0)
    counts.setdefault("written", 0)
    bar = tqdm(total=len(pairs), desc=f"{suite} episodes", unit="ep", disable=not progress)
    key = jax.random.PRNGKey(seed)
    for b, ids in enumerate(env.scene_batches(pairs, batch)):     # one batch = one scene's model
        chunk = [pairs[i] for i in ids]
        t_ids = np.array([p[0] for p in chunk])
        i_ids = np.array([p[1] for p in chunk])
        pad = batch - len(chunk)            # keep one batch shape (one compile per scene)
        t_run, i_run = np.pad(t_ids, (0, pad), mode="edge"), np.pad(i_ids, (0, pad), mode="edge")
        out = expert.run(env, t_run, i_run, jax.random.fold_in(key, b), observe=True, variation=variation)
        out["success"] = out["success"][:len(chunk)]
        counts["attempted"] += len(chunk)
        for episode in episodes_from_rollout(env, out, t_ids, i_ids):
            counts["written"] += 1
            yield episode
        bar.update(len(chunk))
        bar.set_postfix(success=f"{counts['written']}/{counts['attempted']}")
    bar.close()


def generate(suite: str, episodes_per_task: int, out_dir: str, *, name: str | None = None,
             image_size: int = 224, batch: int = 8, seed: int = 0, task_ids=None, image_encoding: str = "jpeg",
             variation=None, progress: bool = True, robot: str = "hand") -> dict:
    """Roll out the expert on every (task, episode) and write the successes; returns counts and the path.
    Actions are ours with either robot (with the Panda they map exactly onto LIBERO's OSC_POSE actions,
    sim/action_frames.py), so its demos train the same policy head as LIBERO's re-rendered ones."""
    counts = {"attempted": 0, "written": 0}
    stream = expert_episodes(suite, episodes_per_task, image_size=image_size, batch=batch, seed=seed,
                             task_ids=task_ids, variation=variation, progress=progress, counts=counts,
                             robot=robot)
    path = rlds_writer.write_rlds_dataset(
        stream, data_dir=out_dir, name=name or suite, image_shape=(image_size, image_size, 3),
        depth_shape=(image_size, image_size), image_encoding=image_encoding,
        description=f"scripted-expert demonstrations of the MJX {suite} suite (successful episodes only)")
    return dict(counts, path=path)


FLAGS = flags.FLAGS
flags.DEFINE_enum("suite", "libero_spatial", list(suites.SUITES), "Suite to generate.")
flags.DEFINE_integer("episodes_per_task", 50, "Episodes per task (initial state k % 50).")
flags.DEFINE_string("out", None, "TFDS data dir to write into.")
flags.DEFINE_string("name", None, "Dataset name (default: the suite).")
flags.DEFINE_integer("image_size", 224, "Square camera resolution.")
flags.DEFINE_integer("batch", 8, "Worlds stepped together.")
flags.DEFINE_integer("seed", 0, "Expert-noise seed.")
flags.DEFINE_enum("image_encoding", "jpeg", ["jpeg", "png"], "Image encoding in the dataset.")
flags.DEFINE_list("tasks", None, "Optional subset of task indices.")
flags.DEFINE_enum("robot", "hand", ["hand", "panda"], "The Cartesian hand, or LIBERO's Panda under OSC_POSE.")


def main(argv):
    del argv
    if not FLAGS.out:
        raise app.UsageError("--out=DIR is required")
    task_ids = None if FLAGS.tasks is None else [int(t) for t in FLAGS.tasks]
    result = generate(FLAGS.suite, FLAGS.episodes_per_task, FLAGS.out, name=FLAGS.name,
                      image_size=FLAGS.image_size, batch=FLAGS.batch, seed=FLAGS.seed, task_ids=task_ids,
                      image_encoding=FLAGS.image_encoding, robot=FLAGS.robot)
    print(f"wrote {result['written']} of {result['attempted']} episodes to {result['path']}")


if __name__ == "__main__":
    app.run(main)



"""Batched closed-loop evaluation in the MJX suites: success per task and per suite, tables, GIFs.

All (task, initial state) pairs of a suite are stepped together in batches of `batch_size` worlds of
one LIBERO scene each (the split that fits memory; a scene's last batch is padded to keep one compiled
shape), and the policy is called on the whole batch. Any object with `act(obs) -> [B, T, 7]` is a policy (duck typing): the
trained `GeoVLAPolicy`, `RandomPolicy` (the baseline), or a replay of recorded actions in tests.
An episode succeeds when the suite's goal predicates hold at any control step before `max_steps`
(LIBERO ends an episode at its first success).
"""

from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np

from geovla_jax.evaluation.reports import save_gif
from geovla_jax.evaluation.closed_loop import rollout
from geovla_jax.serving.strategies import OpenLoop, make_strategy
from geovla_jax.sim import suites, variations


class RandomPolicy:
    """Uniform actions in the simulator's action box [-1, 1]^7: the baseline a policy must beat."""

    def __init__(self, chunk: int = 16, action_dim: int = 7, seed: int = 0):
        self.chunk, self.action_dim = chunk, action_dim
        self._rng = np.random.default_rng(seed)

    def act(self, obs, seed=None):
        b = np.shape(obs["image"])[0]
        return self._rng.uniform(-1.0, 1.0, (b, self.chunk, self.action_dim)).astype(np.float32)


def strategy_factory(eval_settings) -> Callable:
    """config.eval (or a dict with its keys) -> a function returning a fresh execution strategy: open loop
    `open_loop_steps`, or the adaptive ensemble of `ensemble_horizon` chunks with `ensemble_alpha`."""
    e = eval_settings
    return lambda: make_strategy(e["strategy"], open_loop_steps=e["open_loop_steps"], horizon=e["ensemble_horizon"],
                                 alpha=e["ensemble_alpha"])


def episode_pairs(num_tasks: int, episodes_per_task: int, task_ids=None) -> list[tuple[int, int]]:
    """(task, initial state) pairs in evaluation order: episode k of a task uses fixed state k % 50."""
    tasks = range(num_tasks) if task_ids is None else [int(t) for t in task_ids]
    bad = [t for t in tasks if not 0 <= t < num_tasks]
    if bad:
        raise ValueError(f"task ids {bad} are outside [0, {num_tasks})")
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    return suites.episode_pairs(tasks, episodes_per_task)


def evaluate(policy, suite: str, *, episodes_per_task: int = 50, task_ids=None, variation=None,
             image_size: int = 64, batch_size: int = 64, strategy_fn: Callable | None = None,
             max_steps: int | None = None, num_videos: int = 0, video_dir: str | None = None,
             progress: bool = True, env=None) -> dict:
    """Success of `policy` on every (task, episode) of `suite`; JSON-ready dict (see `results_table`).

    strategy_fn() -> a fresh execution strategy per batch (default: open loop, 8 actions per chunk).
    """
    from tqdm import tqdm

    from geovla_jax.sim import env as sim_env

    env = env or sim_env.make_env(suite, image_size=image_size)
    strategy_fn = strategy_fn or (lambda: OpenLoop(8))
    pairs = episode_pairs(len(env.tasks), episodes_per_task, task_ids)
    max_steps = max_steps or env.max_steps()
    batches = list(env.scene_batches(pairs, batch_size))       # a batch of worlds is one LIBERO scene
    batch_size = max(1, max(len(ids) for ids in batches))
    success = np.zeros(len(pairs), bool)
    length = np.zeros(len(pairs), np.int32)
    calls, t0 = 0, time.time()
    label = suite if variation is None else f"{suite} {variation['kind']}={variation['level']}"
    bar = tqdm(total=len(pairs), desc=label, unit="ep", disable=not progress, dynamic_ncols=True)
    for b, ids in enumerate(batches):
        chunk = [pairs[i] for i in ids]
        pad = batch_size - len(chunk)          # one batch shape: one compile of the policy (and env per scene)
        t_ids = np.pad(np.array([p[0] for p in chunk]), (0, pad), mode="edge")
        i_ids = np.pad(np.array([p[1] for p in chunk]), (0, pad), mode="edge")
        record = min(num_videos, len(chunk)) if b == 0 and video_dir else 0
        out = rollout(env, policy, t_ids, i_ids, strategy=strategy_fn(), max_steps=max_steps,
                      variation=variation, record=record)
        success[ids] = out["success"][:len(chunk)]
        length[ids] = out["length"][:len(chunk)]
        calls += out["policy_calls"]
        if record:
            for w in range(record):
                path = os.path.join(video_dir, f"{suite}_task{t_ids[w]}_init{i_ids[w]}.gif")
                save_gif(out["frames"][:, w], path)
        bar.update(len(chunk))
        bar.set_postfix(success=f"{success[np.concatenate(batches[:b + 1])].mean():.2f}")
    bar.close()
    tasks = []
    task_of = np.array([p[0] for p in pairs])
    for t in dict.fromkeys(task_of.tolist()):
        rows = task_of == t
        tasks.append(dict(task_id=int(t), instruction=env.tasks[t].instruction, episodes=int(rows.sum()),
                          successes=int(success[rows].sum()), success_rate=float(success[rows].mean()),
                          mean_success_length=float(length[rows & success].mean()) if success[rows].any() else None))
    return dict(suite=suite, variation=variation, episodes=len(pairs), successes=int(success.sum()),
                success_rate=float(success.mean()), max_steps=int(max_steps), tasks=tasks,
                policy_calls=int(calls), wall_s=round(time.time() - t0, 2),
                episode_success=success.tolist())


def sweep_variation(policy, suite: str, kind: str, **kwargs) -> dict:
    """{level: evaluate(...)} over the paper's levels of one variation kind (base included)."""
    if kind not in variations.KINDS:
        raise ValueError(f"variation must be one of {variations.KINDS}, got {kind!r}")
    return {str(level): evaluate(policy, suite, variation={"kind": kind, "level": level}, **kwargs)
            for level in variations.levels(kind)}

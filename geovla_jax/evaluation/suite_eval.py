"""Batched closed-loop evaluation in the MJX suites: success per task and per suite, tables, GIFs.

All (task, initial state) pairs of a suite are stepped together in batches of `batch_size` worlds of
one LIBERO scene each (the split that fits memory; a scene's last batch is padded to keep one compiled
shape), and the policy is called on the whole batch. Any object with `act(obs) -> [B, T, 7]` is a policy (duck typing): the
trained `GeoVLAPolicy`, `RandomPolicy` (the baseline), or a replay of recorded actions in tests.
An episode succeeds when the suite's goal predicates hold at any control step before `max_steps`
(LIBERO ends an episode at its first success).
"""

from __future__ import annotations

import logging
import os
import time
from typing import Callable

import jax
import numpy as np

from geovla_jax.serving.strategies import OpenLoop, action_block, make_strategy
from geovla_jax.shared.files import write_json, write_text
from geovla_jax.sim import per_scene, suites, variations

log = logging.getLogger(__name__)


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
    return [(t, k % suites.NUM_INITS) for t in tasks for k in range(episodes_per_task)]


def observation(env, state, task_ids) -> dict:
    """The policy's view of a batch of worlds (numpy): RGB-D, camera, ee state, instructions."""
    obs = jax.device_get(env.observe(state))
    obs = {k: np.asarray(v) for k, v in obs.items()}
    obs["instruction"] = env.instructions(task_ids)
    return obs


@per_scene.cache
def block_runner(core, record: int = 0):
    """jit((state, actions [N, K, 7], success [N], length [N], t0, max_steps) -> (state, success, length,
    frames uint8 [K, record, H, W, 3])): K control steps of one action block as one scan.

    Per step as the step-by-step loop does it: the frame of the first `record` worlds before the step
    (rendered for those worlds only), the step, then the goal predicates; `length` takes the first step
    at which a world's goals hold, and steps at or past `max_steps` change neither (the block still has
    one shape, hence one compile per block length). Built once per (scene, record), so a suite's batches
    of one scene share it, and released with the compiled scene (`sim.per_scene.cache`: weakly keyed by
    the core, of which env.get_core keeps a few).
    """
    import jax.numpy as jnp

    def run(state, actions, success, length, t0, max_steps):
        def body(carry, action):
            state, success, length, t = carry
            frame = ()
            if record:
                head = jax.tree_util.tree_map(lambda x: x[:record], state)
                frame = core.observe_fn(head)["image"]
            state = core.step_fn(state, jnp.clip(action, -1.0, 1.0))
            ok = core.success_fn(state) & (t < max_steps)
            length = jnp.where(ok & ~success, t + 1, length)
            return (state, success | ok, length, t + 1), frame

        (state, success, length, _), frames = jax.lax.scan(body, (state, success, length, t0),
                                                           jnp.swapaxes(actions, 0, 1))
        return state, success, length, frames

    return jax.jit(run)


def rollout(env, policy, task_ids, init_ids, *, strategy=None, max_steps: int | None = None, variation=None,
            record: int = 0) -> dict:
    """One batch of worlds, closed loop until all succeeded or `max_steps` passed.

    The strategy hands over every action it executes before its next query (`strategies.action_block`:
    k actions of a chunk for open loop, one for the ensemble); those run on the device as one jitted scan,
    so the host renders an observation only when the policy is queried and syncs once per block.
    Returns success bool [N], length int [N] (control steps to the first success, else max_steps),
    policy_calls, and `frames` uint8 [steps, record, H, W, 3] of the first `record` worlds.
    """
    import jax.numpy as jnp

    strategy = strategy or OpenLoop(8)
    strategy.reset()
    task_ids, init_ids = np.asarray(task_ids), np.asarray(init_ids)
    max_steps = max_steps or env.max_steps()
    state = env.reset(jax.random.PRNGKey(0), task_ids, init_ids, variation=variation)
    n = len(task_ids)
    success = jnp.zeros(n, bool)
    length = jnp.full(n, max_steps, jnp.int32)
    run = block_runner(env.core_of(state.scene), record)
    frames, calls, t = [], 0, 0

    def query():
        nonlocal calls
        calls += 1
        chunk = np.asarray(policy.act(observation(env, state, task_ids)))
        if chunk.ndim != 3 or chunk.shape[0] != n or chunk.shape[2] != 7:
            raise ValueError(f"policy.act returned shape {chunk.shape}; expected [B={n}, T, 7]")
        return chunk

    while t < max_steps:
        actions = action_block(strategy, query)
        if not np.isfinite(actions).all():
            raise FloatingPointError(f"policy produced non-finite actions at step {t}")
        state, success, length, block_frames = run(state, jnp.asarray(actions, jnp.float32), success, length,
                                                   t, max_steps)
        if record:
            frames.append(np.asarray(block_frames)[:max_steps - t])
        t += actions.shape[1]
        if bool(success.all()):
            break
    out = dict(success=np.asarray(success), length=np.asarray(length), policy_calls=calls)
    if record:   # up to the step at which the last world succeeded, as a step-by-step loop stops
        out["frames"] = np.concatenate(frames)[:int(out["length"].max()) if out["success"].all() else max_steps]
    return out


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


# ---------------------------------------------------------------- reports

def results_table(results: dict, title: str | None = None) -> str:
    """Markdown: one row per task, then the suite's row."""
    lines = [f"### {title or results['suite']}", "", "| task | instruction | success | rate |",
             "|---:|---|---:|---:|"]
    for t in results["tasks"]:
        lines.append(f"| {t['task_id']} | {t['instruction']} | {t['successes']}/{t['episodes']} | "
                     f"{100 * t['success_rate']:.1f}% |")
    lines.append(f"| **all** | {results['suite']} | {results['successes']}/{results['episodes']} | "
                 f"**{100 * results['success_rate']:.1f}%** |")
    return "\n".join(lines) + "\n"


def comparison_table(named: dict, title: str) -> str:
    """Markdown: rows = named results (e.g. policy vs random, or variation levels), columns = tasks."""
    first = next(iter(named.values()))
    task_ids = [t["task_id"] for t in first["tasks"]]
    lines = [f"### {title}", "", "| | " + " | ".join(f"task {t}" for t in task_ids) + " | suite |",
             "|---|" + "---:|" * (len(task_ids) + 1)]
    for name, res in named.items():
        rates = {t["task_id"]: t["success_rate"] for t in res["tasks"]}
        cells = [f"{100 * rates[t]:.1f}%" for t in task_ids]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | **{100 * res['success_rate']:.1f}%** |")
    return "\n".join(lines) + "\n"


def write_report(out_dir: str, name: str, payload: dict, markdown: str) -> tuple[str, str]:
    """`<out_dir>/<name>.json` and `<name>.md`; returns both paths."""
    json_path, md_path = os.path.join(out_dir, f"{name}.json"), os.path.join(out_dir, f"{name}.md")
    write_json(json_path, payload)
    write_text(md_path, markdown)
    return json_path, md_path


def save_gif(frames: np.ndarray, path: str, fps: int = 20, scale: int = 4) -> str | None:
    """frames uint8 [T, H, W, 3] -> animated GIF (nearest-upscaled `scale`x so small renders are visible)."""
    try:
        from PIL import Image
    except ImportError:
        log.warning("Pillow is not installed: no GIF written to %s", path)
        return None
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    frames = np.repeat(np.repeat(np.asarray(frames, np.uint8), scale, axis=1), scale, axis=2)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path

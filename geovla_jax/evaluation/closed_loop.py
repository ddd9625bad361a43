"""One batch of worlds, closed loop: the policy queried on the whole batch, the actions between two
queries run on the device as one jitted scan of step + goal predicates.

The host renders an observation only when the policy asks and syncs once per action block, so the
accelerator runs the simulator without a Python round trip per control step.
"""

from __future__ import annotations

import jax
import numpy as np

from geovla_jax.serving.strategies import OpenLoop, action_block
from geovla_jax.shared import compiling
from geovla_jax.sim import per_scene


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

    return compiling.jit(run)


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

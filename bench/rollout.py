"""Closed-loop control steps/s: the scanned rollout (`evaluation.rollout`, one jitted scan per action
block) against a host loop that dispatches step, success and a sync per control step, same run.

    python bench/rollout.py                                    # CPU: 64 worlds, 32 px, open loop 8
    python bench/rollout.py --batch=1024 --image_size=224      # accelerator

The policy returns zeros at once (no model), so the rows time the simulator loop alone: rendering at
each query, stepping, the goal predicates, and the host's share. Both loops run the same episodes
to the same horizon (zero actions never succeed) and are timed after a compiling warm-up run.
"""

import argparse
import time

import common


class Still:
    """A policy of zero actions: what is left is the loop's own cost."""

    def __init__(self, chunk=16):
        self.chunk = chunk

    def act(self, obs):
        import numpy as np
        return np.zeros((len(obs["image"]), self.chunk, 7), np.float32)


def host_loop(env, policy, t_ids, i_ids, k, max_steps):
    """The per-step loop evaluation.rollout replaced: three dispatches and a sync per control step."""
    import jax
    import numpy as np
    from geovla_jax.evaluation import observation
    from geovla_jax.serving.strategies import OpenLoop

    strategy = OpenLoop(k)
    state = env.reset(jax.random.PRNGKey(0), t_ids, i_ids)
    success = np.zeros(len(t_ids), bool)
    for _ in range(max_steps):
        action = strategy(lambda: policy.act(observation(env, state, t_ids)))
        state = env.step(state, np.clip(action, -1.0, 1.0))
        success |= np.asarray(env.success(state))
        if success.all():
            break
    return success


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="libero_goal")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--image_size", type=int, default=32)
    ap.add_argument("--open_loop", type=int, default=8)
    ap.add_argument("--max_steps", type=int, default=48)
    args = ap.parse_args()

    import numpy as np
    from geovla_jax import evaluation
    from geovla_jax.serving.strategies import OpenLoop
    from geovla_jax.sim import env as sim_env

    print(common.environment(), flush=True)
    env = sim_env.make_env(args.suite, image_size=args.image_size)
    t_ids = np.arange(args.batch) % len(env.tasks)
    i_ids = np.arange(args.batch) % 50
    policy = Still()
    rows = {
        "scanned": lambda: evaluation.rollout(env, policy, t_ids, i_ids, strategy=OpenLoop(args.open_loop),
                                              max_steps=args.max_steps),
        "host loop": lambda: host_loop(env, policy, t_ids, i_ids, args.open_loop, args.max_steps),
    }
    rates = {}
    for name, fn in rows.items():
        t0 = time.perf_counter()
        fn()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        fn()
        s = time.perf_counter() - t0
        rates[name] = args.batch * args.max_steps / s
        print(f"{name:>9}: {args.batch} worlds x {args.max_steps} steps, open loop {args.open_loop}, "
              f"{args.image_size}px: {s:.2f}s = {rates[name]:.0f} world-steps/s (first run {compile_s:.1f}s)",
              flush=True)
    print(f"scanned / host loop: x{rates['scanned'] / rates['host loop']:.2f}")


if __name__ == "__main__":
    main()

"""Wall time of one full suite evaluation (10 tasks x 50 episodes) with a random-weight GeoVLA policy.

    python bench/suite_eval.py --variant=tiny                      # tiny policy, 224 px camera
    python bench/suite_eval.py --variant=paper --batch=100         # the 7B policy, bf16 weights
    python bench/suite_eval.py --variant=tiny --episodes=1 --max_steps=4 --image_size=32   # CPU smoke run

Random weights (timing does not depend on them; the episodes fail and so run to the horizon, the
worst case). Everything is stepped in batches of `--batch` worlds, the policy is called every
`--open_loop` control steps. Reports compile (first batch) and steady-state wall time separately and the
total, which is what a user waits for.
"""

import argparse
import time

import common


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="tiny")
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--episodes", type=int, default=50, help="per task")
    ap.add_argument("--batch", type=int, default=100, help="worlds stepped together")
    ap.add_argument("--image_size", type=int, default=224)
    ap.add_argument("--open_loop", type=int, default=8)
    ap.add_argument("--max_steps", type=int, default=0, help="0 = the suite's horizon")
    ap.add_argument("--param_dtype", default="bfloat16")
    args = ap.parse_args()

    from geovla_jax.configs import libero
    from geovla_jax import evaluation
    from geovla_jax.data.synthetic import synthetic_statistics
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.strategies import OpenLoop
    from geovla_jax.sim import env as sim_env

    print(common.environment(), flush=True)
    config = libero.get_config(args.variant)
    config.model.vlm.checkpoint = "none"
    params = common.random_params(config, dtype=args.param_dtype)
    policy = GeoVLAPolicy(config, params, synthetic_statistics(config))
    env = sim_env.make_env(args.suite, image_size=args.image_size)
    kwargs = dict(image_size=args.image_size, batch_size=args.batch, env=env, max_steps=args.max_steps or None,
                  strategy_fn=lambda: OpenLoop(args.open_loop), progress=False)

    t0 = time.perf_counter()   # one batch of one task: compiles the env step, render and `act`
    evaluation.evaluate(policy, args.suite, episodes_per_task=args.batch, task_ids=[0], **kwargs)
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = evaluation.evaluate(policy, args.suite, episodes_per_task=args.episodes, **kwargs)
    wall_s = time.perf_counter() - t0
    print(f"variant={args.variant} suite={args.suite} episodes={res['episodes']} batch={args.batch} "
          f"image={args.image_size}px horizon={res['max_steps']} open_loop={args.open_loop} "
          f"policy calls={res['policy_calls']}")
    print(f"first batch (compile + run) {first_s:.1f}s; suite {wall_s:.1f}s = {wall_s / 60:.2f} min "
          f"({res['episodes'] / wall_s:.1f} episodes/s); success {res['success_rate']:.3f} (random weights)")


if __name__ == "__main__":
    main()

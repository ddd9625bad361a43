"""Closed-loop evaluation of a policy in the MJX suites: batched rollouts, success per task and suite,
the 3D variation sweeps, and their JSON / markdown reports (`evaluation.evaluate(policy, suite)`).

Any object with `act(obs) -> [B, T, 7]` is a policy; chunks become per-step actions by the execution
strategies of serving/strategies.py.
"""

from geovla_jax.evaluation.suite_eval import (RandomPolicy, block_runner, comparison_table, episode_pairs,
                                              evaluate, observation, results_table, rollout, save_gif,
                                              strategy_factory, sweep_variation, write_report)

__all__ = ["RandomPolicy", "block_runner", "comparison_table", "episode_pairs", "evaluate", "observation",
           "results_table", "rollout", "save_gif", "strategy_factory", "sweep_variation", "write_report"]

"""Closed-loop evaluation of a policy in the MJX suites (`evaluation.evaluate(policy, suite)`).

  rollout     one batch of worlds closed loop; the actions between queries as one jitted scan
  suite_eval  every (task, initial state) of a suite in scene batches; variation sweeps; the random baseline
  reports     markdown tables, JSON, GIFs

Any object with `act(obs) -> [B, T, 7]` is a policy; chunks become per-step actions by the execution
strategies of serving/strategies.py.
"""

from geovla_jax.evaluation.reports import comparison_table, results_table, save_gif, write_report
from geovla_jax.evaluation.rollout import block_runner, observation, rollout
from geovla_jax.evaluation.suite_eval import (RandomPolicy, episode_pairs, evaluate, strategy_factory,
                                              sweep_variation)

__all__ = ["RandomPolicy", "block_runner", "comparison_table", "episode_pairs", "evaluate", "observation",
           "results_table", "rollout", "save_gif", "strategy_factory", "sweep_variation", "write_report"]

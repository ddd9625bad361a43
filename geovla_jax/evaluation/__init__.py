"""Closed-loop evaluation of a policy in the MJX suites (`evaluation.evaluate(policy, suite)`).

  closed_loop one batch of worlds closed loop (`rollout`); the actions between queries as one jitted scan
  suite_eval  every (task, initial state) of a suite in scene batches; variation sweeps; the random baseline
  reports     markdown tables, JSON, GIFs (numpy only)

Any object with `act(obs) -> [B, T, 7]` is a policy; chunks become per-step actions by the execution
strategies of serving/strategies.py.

The names below load lazily, so `geovla_jax.evaluation.reports` imports without JAX: LIBERO's own
evaluation client (geovla_jax/libero/evaluate.py) writes eval.py's tables from a venv that has only numpy.
"""

import importlib

_NAMES = {
    "comparison_table": "reports", "results_table": "reports", "save_gif": "reports", "write_report": "reports",
    "block_runner": "closed_loop", "observation": "closed_loop", "rollout": "closed_loop",
    "RandomPolicy": "suite_eval", "episode_pairs": "suite_eval", "evaluate": "suite_eval",
    "strategy_factory": "suite_eval", "sweep_variation": "suite_eval",
}
__all__ = sorted(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        return getattr(importlib.import_module(f"geovla_jax.evaluation.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'geovla_jax.evaluation' has no attribute {name!r}")

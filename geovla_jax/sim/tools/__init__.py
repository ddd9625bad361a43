"""The sim's offline commands: they write the data files and datasets the run-time modules read.

Apart from the run-time modules (`geovla_jax.sim`) so that evaluation, training and serving never import
a BDDL reader or a dataset writer, and so that what runs offline is plain from the tree:

  task_table.py     CLI writing sim/data/libero_tasks.json from LIBERO's BDDL files (suites.load_table reads it)
  bddl.py           reader for LIBERO's BDDL task files (objects, fixtures, regions, init, goal, language)
  generate.py       CLI: expert demonstrations -> RLDS TFDS dataset; expert_episodes yields them as dicts
  expert_report.py  CLI: the expert's success per task over the 50 initial states, README's tables
"""

"""LIBERO's own task set (130 tasks, 5 suites) in MJX (docs/architecture.md §4).

  bddl.py           reader for LIBERO's BDDL task files (objects, fixtures, regions, init, goal, language)
  task_table.py     CLI writing data/libero_tasks.json from LIBERO's BDDL files; load() reads it at run time
  suites.py         the five suites in LIBERO's order: get_suite(name) -> [Task(.instruction, .goals, ...)]
  objects.py        LIBERO's object categories as boxes (size, colour, grasp point, regions)
  fixtures.py       tables, cabinets (3 drawers), stove (knob), microwave (door), rack, caddy, shelf
  layout.py         a scene's model spec and per-task tables (placements, slots, goal rows, expert order)
  scene.py          MJCF builder: one model per LIBERO scene
  camera.py         RGB-D: the tiled culled ray caster (render_batch; render_mjx_ray the reference)
  env.py            batched pure-functional env: make_env(suite).reset / step / observe / success
  predicates.py     On / In / Open / Close / TurnOn / TurnOff in JAX
  variations.py     height / scale / camera / support variations (reset(..., variation=...))
  expert.py         scripted expert (policy, run)
  expert_report.py  CLI: the expert's success per task over the 50 initial states
  generate.py       CLI: expert demonstrations -> RLDS TFDS dataset
"""

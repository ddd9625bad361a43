"""LIBERO's own task set (130 tasks, 5 suites) in MJX (docs/architecture.md §4).

Run-time modules (what evaluation, training and serving import):
  suites.py         the five suites in LIBERO's order: get_suite(name) -> [Task(.instruction, .goals, ...)];
                    load_table() reads data/libero_tasks.json
  objects.py        LIBERO's object categories as boxes (size, colour, grasp point, regions)
  fixtures.py       tables, cabinets (3 drawers), stove (knob), microwave (door), rack, caddy, shelf
  layout.py         a scene's model spec and its TaskTables (placements, slots, goal rows in expert order)
  scene.py          MJCF builder: one model per LIBERO scene
  panda.py          LIBERO's robot (robosuite's Panda, gripper, mount) as primitives; not yet in the scenes
  osc.py            robosuite's OSC_POSE controller and finger ramp over mjx.Data (control_step)
  camera.py         RGB-D: the tiled culled ray caster (render_batch; render_mjx_ray the reference)
  env.py            batched pure-functional env: make_env(suite).reset / step / observe / success
  initial_state.py  the sampler of LIBERO-style initial states (env's reset): table regions, attachments
  predicates.py     On / In / Open / Close / TurnOn / TurnOff in JAX
  variations.py     height / scale / camera / support variations (reset(..., variation=...))
  expert.py         scripted expert (policy, run)
  per_scene.py      @cache for functions other modules jit per compiled scene, released with the scene

Offline commands (tools/, apart so that no run-time path imports them):
  tools/task_table.py, tools/bddl.py   LIBERO's BDDL files -> data/libero_tasks.json
  tools/generate.py                    expert demonstrations -> RLDS TFDS dataset (expert_episodes: as dicts)
  tools/expert_report.py               the expert's success per task over the 50 initial states
"""

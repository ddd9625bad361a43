"""LIBERO-like manipulation suites in MJX (DESIGN §4).

  scene.py       the one MJCF tabletop scene all tasks share (primitives MJX collides and ray-casts)
  camera.py      RGB-D from `mjx.ray`, in `geovla_jax.geometry`'s conventions
  env.py         batched pure-functional env: make_env(suite).reset / step / observe / success / max_steps
  suites.py      the five suites as data: get_suite(name) -> [Task(.instruction, .goals, ...)]
  predicates.py  On / In / Open / Close / TurnOn / TurnOff in JAX
  variations.py  height / scale / camera / support variations (reset(..., variation=...))
  expert.py      scripted expert (policy, run)
  generate.py    CLI: expert demonstrations -> RLDS TFDS dataset
"""

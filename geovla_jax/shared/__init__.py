"""What every layer uses, and nothing that depends on a layer above.

  errors      every deliberate error, under GeoVLAError (each also the builtin it replaces)
  batch       the batch form every data source produces and the train step takes
  transforms  raw observation -> model input, one definition for loader, train step and policy
  geometry    camera helpers and the full-resolution point map
  parallel    the device mesh, the FSDP partition rule, activation constraints, multi-host start-up
  files       atomic writes (JSON, text, any writer), local or through tf.io.gfile
  compiling   jax.jit with the CPU compiler options every program uses (no fusion emitters)
"""

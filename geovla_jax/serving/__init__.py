"""A trained GeoVLA as a policy, and the ways it reaches a robot or a simulator.

  policy          GeoVLAPolicy: load(dir) from a checkpoint; act(obs) -> [B, 16, 7], one jitted call
  observation     the observation contract, its validation and its numeric part for the device
  inference_form  the trained params laid out for latency (bf16 weights, unrolled layers, fused projections)
  strategies      how chunks become per-step actions (open loop k, CogACT's adaptive ensemble); numpy only
  server          HTTP server over a policy (`python -m geovla_jax.serving.server --checkpoint=DIR`), bounded:
                  body size, request timeout, connections
  client          the numpy-only client a robot (or another Python environment) runs
"""

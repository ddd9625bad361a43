"""Training, bottom to top.

  state      TrainState and its shardings (one call of the FSDP rule)
  optimizer  AdamW, clipping, the lr schedule, which parameters are frozen
  step       one optimizer step, pure (state, batch) -> (state, metrics)
  trainer    the compiled init and step of a config on a mesh, from abstract shapes
  flops      analytic FLOPs of the step (the logged MFU)
  metrics    one writer for metrics.jsonl, TensorBoard and W&B
  loop       train(config, workdir): resume, data, steps, checkpoints, logs, in-training evaluation
"""

"""Checkpoints in and out.

  openvla         OpenVLA's HF-format Prismatic checkpoint -> this package's VLM params (names, shapes,
                  layer stacking); config.json -> config.model.vlm
  sharded         the same tensors read straight onto the train state's FSDP shardings, a device slice
                  at a time, so no host holds the whole 7B tree
  safetensors_io  safetensors headers and slices without torch
  orbax_store     GeoVLA's own steps (orbax): train state + statistics + config + assets + data order,
                  saved together; resume; params-only restore for a policy
  assets          files stored inside a step beside the params (the tokenizer), and the tokenizer of a run
  integrity       what a step must hold (its file list and sizes), checked before anything is read

The names of orbax_store and assets are re-exported here: `checkpoints.Checkpointer(workdir, config)`.
"""

from geovla_jax.checkpoints.assets import (TOKENIZER_ASSET, asset_bytes, checkpoint_tokenizer,
                                           file_asset, tokenizer_assets)
from geovla_jax.checkpoints.orbax_store import (ITEMS, Checkpointer, config_from_json, config_to_json,
                                                load_for_inference, read_assets, restore_params)
from geovla_jax.shared.errors import CheckpointError

__all__ = ["CheckpointError", "TOKENIZER_ASSET", "asset_bytes", "checkpoint_tokenizer", "file_asset", "tokenizer_assets", "ITEMS",
           "Checkpointer", "config_from_json", "config_to_json", "load_for_inference", "read_assets", "restore_params"]

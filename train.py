"""Train GeoVLA (the command line of `geovla_jax.training.loop.train`).

  python train.py --config=configs/libero.py:tiny --workdir=/tmp/geovla_tiny
  python train.py --config=configs/libero.py --workdir=DIR \
      --config.model.vlm.checkpoint=/path/to/openvla-7b --config.data.data_dir=/path/to/tfds

Resumes from the latest complete checkpoint in --workdir. SIGTERM/SIGINT: save at the next step boundary
and exit 0. Bad data, a full or read-only disk, a damaged checkpoint: the error's message on stderr, exit 1. Multi-host: launch one process per host (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
JAX_PROCESS_ID, or SLURM), each reads its own share of the data.
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/libero.py:tiny", "Training configuration.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints and TensorBoard logs.")


def main(argv):
    del argv
    from absl import logging as absl_logging
    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every save step at INFO
    if _WORKDIR.value is None:
        raise app.UsageError("--workdir is required")
    from geovla_jax.training import loop

    from geovla_jax.shared.errors import GeoVLAError

    config = _CONFIG.value
    try:
        _, last = loop.train(config, _WORKDIR.value, loop.StopSignal())
    except loop.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except GeoVLAError as e:      # bad data, a full disk, a damaged checkpoint: the message says what to do
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print("final:", {k: round(v, 5) if isinstance(v, float) else v for k, v in last.items()})
    return 0


if __name__ == "__main__":
    app.run(main)

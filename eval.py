"""Evaluate a trained GeoVLA in the batched MJX suites, or sweep one 3D variation.

  python eval.py --checkpoint=runs/demo --suite=libero_goal --episodes_per_task=50
  python eval.py --checkpoint=DIR --variation=height        # the paper's Tables 6-9 in simulation:
  python eval.py --checkpoint=DIR --variation=scale         #   every level of one variation, one table
  python eval.py --checkpoint=DIR --variation=camera --suite=libero_spatial
  python eval.py --config=configs/libero.py:tiny --checkpoint=DIR   # eval settings from config.eval

Writes `<out>/<name>.json` and `<name>.md` (success per task and per suite; for a variation one row per
level), a few rollouts as GIFs, and prints the table. The model, its statistics and its config come
from the checkpoint; --config only supplies `config.eval` defaults, and flags given on the command line
win over both.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config whose `eval` fields set the defaults "
                                          "(default: the checkpoint's own config.eval).")
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Training work dir or its checkpoints/ dir.")
# Every setting below defaults to config.eval's field of the same name (geovla_jax/configs/libero.py):
# one source of each default; a flag given on the command line wins.
flags.DEFINE_string("suite", None, "Suite (default config.eval.suite; height defaults to libero_object, support "
                    "to libero_spatial).")
flags.DEFINE_integer("episodes_per_task", None, "Episodes per task (initial state k % 50).")
flags.DEFINE_enum("variation", "", ["", "height", "scale", "camera", "support"], "Sweep a 3D variation.")
flags.DEFINE_list("tasks", None, "Subset of task indices (default: all tasks of the suite).")
flags.DEFINE_integer("batch_size", None, "Worlds stepped together (the split that fits memory).")
flags.DEFINE_enum("strategy", None, ["open_loop", "ensemble"], "How chunks become actions.")
flags.DEFINE_integer("open_loop_steps", None, "Open loop: actions executed per chunk.")
flags.DEFINE_integer("ensemble_horizon", None, "Adaptive ensemble: chunks averaged (K).")
flags.DEFINE_float("ensemble_alpha", None, "Adaptive ensemble: alpha of exp(alpha * cosine).")
flags.DEFINE_integer("image_size", None, "Camera resolution (0 = the model's image size).")
flags.DEFINE_integer("max_steps", None, "Control steps per episode (0 = the suite's LIBERO limit).")
flags.DEFINE_integer("num_videos", None, "Rollouts saved as GIF (first batch).")
flags.DEFINE_string("out", None, "Output dir (default: <checkpoint>/eval).")
FLAGS = flags.FLAGS
SETTINGS = ("suite", "episodes_per_task", "batch_size", "strategy", "open_loop_steps", "ensemble_horizon",
            "ensemble_alpha", "image_size", "max_steps", "num_videos")
VARIATION_SUITES = {"height": "libero_object", "support": "libero_spatial"}   # a raisable basket / a support


def settings(config_eval) -> dict:
    """config.eval's values, with the flags given on the command line winning."""
    out = {name: FLAGS[name].value if FLAGS[name].value is not None else config_eval[name] for name in SETTINGS}
    if FLAGS.variation and FLAGS.suite is None and FLAGS.variation in VARIATION_SUITES:
        out["suite"] = VARIATION_SUITES[FLAGS.variation]
    return out


def main(argv):
    del argv
    from absl import logging as absl_logging
    absl_logging.set_verbosity(absl_logging.WARNING)
    if not _CHECKPOINT.value:
        raise app.UsageError("--checkpoint=DIR is required")
    from geovla_jax import evaluation
    from geovla_jax.serving.policy import GeoVLAPolicy

    policy = GeoVLAPolicy.load(_CHECKPOINT.value)
    s = settings((_CONFIG.value or policy.config).eval)
    image_size = s["image_size"] or policy.config.model.vlm.image_size
    strategy_fn = evaluation.strategy_factory(s)
    out_dir = FLAGS.out or os.path.join(_CHECKPOINT.value, "eval")
    tasks = None if FLAGS.tasks is None else [int(t) for t in FLAGS.tasks]
    kwargs = dict(episodes_per_task=s["episodes_per_task"], task_ids=tasks, image_size=image_size,
                  batch_size=s["batch_size"], strategy_fn=strategy_fn, max_steps=s["max_steps"] or None,
                  num_videos=s["num_videos"], video_dir=out_dir)
    suite = s["suite"]
    if FLAGS.variation:
        by_level = evaluation.sweep_variation(policy, suite, FLAGS.variation, **kwargs)
        name = f"{suite}_{FLAGS.variation}"
        table = evaluation.comparison_table({f"{FLAGS.variation} = {lvl}": r for lvl, r in by_level.items()},
                                            f"{suite}: {FLAGS.variation} variation, success per task and level")
        payload = {"suite": suite, "variation": FLAGS.variation, "settings": s, "levels": by_level}
    else:
        result = evaluation.evaluate(policy, suite, **kwargs)
        name, table, payload = suite, evaluation.results_table(result), dict(result, settings=s)
    json_path, md_path = evaluation.write_report(out_dir, name, payload, table)
    print(table)
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(app.run(main))

"""What an evaluation writes: markdown tables per task and suite, JSON (atomically: sweeps that resume
read these files to decide what is finished), and rollouts as GIFs."""

from __future__ import annotations

import logging
import os

import numpy as np

from geovla_jax.shared.files import write_json, write_text

log = logging.getLogger(__name__)


def results_table(results: dict, title: str | None = None) -> str:
    """Markdown: one row per task, then the suite's row."""
    lines = [f"### {title or results['suite']}", "", "| task | instruction | success | rate |",
             "|---:|---|---:|---:|"]
    for t in results["tasks"]:
        lines.append(f"| {t['task_id']} | {t['instruction']} | {t['successes']}/{t['episodes']} | "
                     f"{100 * t['success_rate']:.1f}% |")
    lines.append(f"| **all** | {results['suite']} | {results['successes']}/{results['episodes']} | "
                 f"**{100 * results['success_rate']:.1f}%** |")
    return "\n".join(lines) + "\n"


def comparison_table(named: dict, title: str) -> str:
    """Markdown: rows = named results (e.g. policy vs random, or variation levels), columns = tasks."""
    first = next(iter(named.values()))
    task_ids = [t["task_id"] for t in first["tasks"]]
    lines = [f"### {title}", "", "| | " + " | ".join(f"task {t}" for t in task_ids) + " | suite |",
             "|---|" + "---:|" * (len(task_ids) + 1)]
    for name, res in named.items():
        rates = {t["task_id"]: t["success_rate"] for t in res["tasks"]}
        cells = [f"{100 * rates[t]:.1f}%" for t in task_ids]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | **{100 * res['success_rate']:.1f}%** |")
    return "\n".join(lines) + "\n"


def write_report(out_dir: str, name: str, payload: dict, markdown: str) -> tuple[str, str]:
    """`<out_dir>/<name>.json` and `<name>.md`; returns both paths."""
    json_path, md_path = os.path.join(out_dir, f"{name}.json"), os.path.join(out_dir, f"{name}.md")
    write_json(json_path, payload)
    write_text(md_path, markdown)
    return json_path, md_path


def save_gif(frames: np.ndarray, path: str, fps: int = 20, scale: int = 4) -> str | None:
    """frames uint8 [T, H, W, 3] -> animated GIF (nearest-upscaled `scale`x so small renders are visible)."""
    try:
        from PIL import Image
    except ImportError:
        log.warning("Pillow is not installed: no GIF written to %s", path)
        return None
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    frames = np.repeat(np.repeat(np.asarray(frames, np.uint8), scale, axis=1), scale, axis=2)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path

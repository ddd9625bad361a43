"""One task's agentview frame from our MJX scene, optionally beside LIBERO's own render of the task (the
README's figure).

    python -m geovla_jax.sim.tools.agentview_figure --suite=libero_goal --task=0 --robot=panda \
        --beside=docs/figures/libero_agentview_libero_goal_0.png --out=docs/figures/agentview_libero_goal_0.png

LIBERO's image comes from `tests/libero_side/robot_frames_probe.py --render` (in LIBERO's venv: its assets
stay there); ours is initial state `--init` of our sampler, so objects stand where our initial states put
them, not where LIBERO's init file does.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
from PIL import Image

from geovla_jax.sim import env as sim_env

GAP = 8                     # px of white between the two images


def render(suite: str, task: int, init: int, size: int, robot: str) -> np.ndarray:
    """Our agentview RGB [size, size, 3] uint8 of (task, init)."""
    env = sim_env.make_env(suite, image_size=size, robot=robot)
    state = env.reset(jax.random.PRNGKey(0), [task], [init])
    return np.asarray(env.observe(state)["image"][0])


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two RGB images of one height, `right` resized to `left`'s height, a white gap between them."""
    h = left.shape[0]
    if right.shape[0] != h:
        w = round(right.shape[1] * h / right.shape[0])
        right = np.asarray(Image.fromarray(right).resize((w, h), Image.BILINEAR))
    gap = np.full((h, GAP, 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_goal")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init", type=int, default=0)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--robot", default="panda", choices=("hand", "panda"))
    p.add_argument("--beside", default="", help="an RGB PNG to put on the right (LIBERO's render)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    image = render(args.suite, args.task, args.init, args.size, args.robot)
    if args.beside:
        image = side_by_side(image, np.asarray(Image.open(args.beside).convert("RGB")))
    Image.fromarray(image).save(args.out)
    print(f"wrote {args.out} ({image.shape[1]}x{image.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The 3D variations of the paper's robustness study, in simulation (DESIGN §4).

    variation = {'kind': 'height' | 'scale' | 'camera' | 'support', 'level': ...}

height  (L2, L1, base, H1): the raised container's stand is 2 / 1 layers lower, as trained, 1 higher
        (layer = 2.5 cm on a 5 cm stand; L2 puts the container on the table). Needs a task with a stand.
scale   (S1, base, L1, L2): the manipulated object's size x 0.8 / 1 / 1.2 / 1.4 (mass unchanged).
camera  (0, 15, 30, 45): the camera eye rotated by that many degrees about the vertical axis through
        the scene centre (depth and extrinsics follow, so point maps stay in the base frame).
support (with, removed): the sponge mat under the manipulated object is taken away, so the object
        starts 2 cm lower on the table. Needs a task whose object starts on the mat.
Variations only edit the task tables; the compiled step is the same.
"""

from __future__ import annotations



LAYER = 0.025
HEIGHT_LEVELS = {"L2": -2, "L1": -1, "base": 0, "H1": 1}
SCALE_LEVELS = {"S1": 0.8, "base": 1.0, "L1": 1.2, "L2": 1.4}
CAMERA_LEVELS = {0: 0.0, 15: 15.0, 30: 30.0, 45: 45.0}
SUPPORT_LEVELS = ("with", "removed")
KINDS = ("height", "scale", "camera", "support")


def key(variation):
    """Hashable cache key of a variation dict (None = base)."""
    if variation is None:
        return None
    return (variation.get("kind"), str(variation.get("level")))


def _check(variation):
    if not isinstance(variation, dict) or "kind" not in variation or "level" not in variation:
        raise ValueError(f"variation must be a dict with 'kind' and 'level', got {variation!r}")
    kind, level = variation["kind"], variation["level"]
    levels = {"height": HEIGHT_LEVELS, "scale": SCALE_LEVELS, "camera": CAMERA_LEVELS,
              "support": SUPPORT_LEVELS}.get(kind)
    if levels is None:
        raise ValueError(f"variation['kind'] must be one of {KINDS}, got {kind!r}")
    if kind == "camera" and level in (0, 15, 30, 45, "0", "15", "30", "45"):
        return kind, int(level)
    if level not in levels:
        raise ValueError(f"variation['level'] for {kind!r} must be one of {list(levels)}, got {level!r}")
    return kind, level


def apply(arrays: dict, tasks, variation) -> None:
    """Edit the task tables of `env.task_arrays` in place for one variation."""
    kind, level = _check(variation)
    for t, task in enumerate(tasks):
        where = f"variation {kind!r}: task {task.suite}[{task.index}] ({task.instruction!r})"
        if kind == "camera":
            arrays["cam_yaw"][t] = CAMERA_LEVELS[level]
        elif kind == "scale":
            slot = task.target_object
            if slot is None:
                raise ValueError(f"{where} moves no object to scale")
            arrays["obj_half"][t, slot] *= SCALE_LEVELS[level]
        elif kind == "height":
            if task.stand is None:
                raise ValueError(f"{where} has no raised container (Task.stand is None)")
            arrays["stand_height"][t] = max(0.0, arrays["stand_height"][t] + HEIGHT_LEVELS[level] * LAYER)
        elif kind == "support" and level == "removed":
            slot = task.mat_slot
            if slot is None:
                raise ValueError(f"{where} has no object on the mat")
            arrays["mocap_present"][t, 4] = False
            arrays["obj_parent"][t, slot] = -1
            arrays["obj_xy"][t, slot] = arrays["mocap_xy"][t, 4]
    return None


def levels(kind: str):
    """The evaluation levels of one variation kind, base included."""
    return {"height": list(HEIGHT_LEVELS), "scale": list(SCALE_LEVELS), "camera": list(CAMERA_LEVELS),
            "support": list(SUPPORT_LEVELS)}[kind]




"""The 3D variations of the paper's robustness study, on LIBERO's tasks (README: Simulator).

    variation = {'kind': 'height' | 'scale' | 'camera' | 'support', 'level': ...}

LIBERO's layouts have no stands or mats, so each kind is defined on what its tasks do have; the base
level is always LIBERO's own layout (what the demonstrations show):
height  (base, H1, H2, H3): the target container (the object, or the owner of the region, that the
        first pick-and-place goal puts something on / in: a plate, a bowl, the basket, the tray)
        raised on a stand by 0 / 2.5 / 5 / 7.5 cm. LIBERO's containers rest on the table, so there is
        no lower level. Needs a task whose destination is such an object resting on the table.
scale   (S1, base, L1, L2): the manipulated object (the first one a goal moves) scaled x 0.8 / 1 / 1.2 /
        1.4 in size (its grasp point, top and finger opening follow; mass unchanged).
camera  (0, 15, 30, 45): the camera eye rotated by that many degrees about the vertical axis through
        the scene centre (depth and extrinsics follow, so point maps stay in the base frame).
support (with, removed): the object the manipulated object starts on (the cookie box or the ramekin
        of libero_spatial) is taken away, so it starts on the table where its support stood.
        Needs a task whose manipulated object starts on another object.
Variations only edit the task tables (layout.task_tables); the compiled step is the same.
"""

from __future__ import annotations

from geovla_jax.sim import layout, objects

LAYER = 0.025
HEIGHT_LEVELS = {"base": 0, "H1": 1, "H2": 2, "H3": 3}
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


def target_container(task) -> str | None:
    """The object the first pick-and-place goal (in the expert's order) puts something on or in."""
    for g, _ in layout.expert_order(task):
        if g[0] in ("on", "in"):
            b = g[2]
            owner = b if b in task.objects else task.regions.get(b, {}).get("target")
            return owner if owner in task.objects else None
    return None


def support_of(task) -> str | None:
    """The object the manipulated object starts on, if any."""
    if not task.moved:
        return None
    for atom in task.init:
        if atom[0] == "on" and atom[1] == task.moved[0] and atom[2] in task.objects:
            return atom[2]
    return None


def applicable(task, kind: str) -> bool:
    """Whether a variation kind changes this task (ablation and evaluation pick their tasks with it)."""
    if kind == "camera":
        return True
    if kind == "scale":
        return bool(task.moved)
    if kind == "height":
        c = target_container(task)
        return c is not None and c not in task.moved and any(
            a[0] == "on" and a[1] == c and task.regions.get(a[2], {}).get("ranges") for a in task.init)
    if kind == "support":
        return support_of(task) is not None
    raise ValueError(f"variation kind must be one of {KINDS}, got {kind!r}")


def require(tasks, variation) -> None:
    """Raise naming the first task that `variation` cannot change (see `applicable`)."""
    if variation is None:
        return
    kind, _ = _check(variation)
    for task in tasks:
        if not applicable(task, kind):
            why = {"scale": "moves no object", "height": "puts nothing into an object resting on the table",
                   "support": "has no object under the manipulated one"}[kind]
            raise ValueError(f"variation {kind!r}: task {task.suite}[{task.index}] ({task.instruction!r}) {why}")


def apply(tables: layout.TaskTables, tasks, spec, variation) -> None:
    """Edit the task tables of `layout.task_tables` in place for one variation (tasks it cannot change
    are left as they are; `require` rejects them at reset)."""
    kind, level = _check(variation)
    X = len(spec.fixtures)
    objs = [n for n, _ in spec.objects]
    for t, task in enumerate(tasks):
        if not applicable(task, kind):
            continue
        if kind == "camera":
            tables.cam_yaw[t] = CAMERA_LEVELS[level]
        elif kind == "scale":
            s = SCALE_LEVELS[level]
            for name in ("slot_size", "slot_pos", "slot_grasp", "slot_ipos", "slot_rim"):
                getattr(tables, name)[t, 0] *= s
            tables.slot_grip[t, 0] = min(tables.slot_grip[t, 0] * s, 0.04)
            tables.obj_top[t, tables.slot_obj[t, 0]] *= s
        elif kind == "height":
            o = objs.index(target_container(task))
            h = HEIGHT_LEVELS[level] * LAYER
            if h > 0:
                hx, hy = objects.CATEGORIES[dict(spec.objects)[objs[o]]].half_xy
                tables.stand_obj[t] = o
                tables.stand_half[t] = (hx + 0.01, hy + 0.01, h / 2)
                tables.ent_dz[t, X + o] = h
        elif kind == "support" and level == "removed":
            moved, under = X + objs.index(task.moved[0]), X + objs.index(support_of(task))
            for name in ("ent_kind", "ent_ranges", "ent_nranges", "ent_yaw", "ent_owner", "ent_local", "ent_art",
                         "ent_jitter"):
                getattr(tables, name)[t, moved] = getattr(tables, name)[t, under]
            tables.ent_kind[t, under] = layout.PLACE_ABSENT
    return None


def levels(kind: str):
    """The evaluation levels of one variation kind, base included."""
    return {"height": list(HEIGHT_LEVELS), "scale": list(SCALE_LEVELS), "camera": list(CAMERA_LEVELS),
            "support": list(SUPPORT_LEVELS)}[kind]

"""Where LIBERO puts its robot and its agentview camera in each of its five problem types, relative to the
table top (our scenes' frame: LIBERO's workspace frame shifted so the table top is z = 0, scene.py).

Measured from LIBERO itself by `tests/libero_side/robot_frames_probe.py` into
`sim/data/libero_robot_frames.json` (one task per problem type, read after reset). What differs between
the types: the kitchen and plain tabletop scenes stand a MountedPanda 0.012 m above the table top at
x = -0.66; the study's table is smaller, so its mount stands at x = -0.55, 0.027 m above its top; living
room and floor scenes use LIBERO's OnTheGroundPanda (no mount), whose link0 sits 0.017 m below the living
room table's top and on the floor. The agentview camera (fovy 45 everywhere) is pitched 38.9 degrees down
over the kitchen, tabletop and study tables and 31.9 degrees over the living room table and the floor.
The eye-in-hand camera is the same in all: on the flange body, 0.05 m along its x, fovy 75.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import numpy as np

FRAMES_PATH = os.path.join(os.path.dirname(__file__), "data", "libero_robot_frames.json")
PROBLEMS = ("LIBERO_Tabletop_Manipulation", "LIBERO_Kitchen_Tabletop_Manipulation",
            "LIBERO_Living_Room_Tabletop_Manipulation", "LIBERO_Study_Tabletop_Manipulation",
            "LIBERO_Floor_Manipulation")


@dataclasses.dataclass(frozen=True)
class Arena:
    """One problem type's robot base and cameras, in the scene frame (table top at z = 0)."""
    problem: str
    base_pos: tuple               # link0's position (its frame is axis-aligned with the scene's)
    mount: bool                   # a RethinkMount under it (drawn), else nothing
    agentview_pos: tuple
    agentview_quat: tuple         # wxyz, MuJoCo camera axes (looks along -z, y up)
    agentview_fovy: float
    wrist_pos: tuple              # eye-in-hand camera in the flange body's frame
    wrist_quat: tuple
    wrist_fovy: float

    @property
    def agentview_target(self) -> tuple:
        """Where the agentview camera's optical axis meets the table plane (for look-at cameras)."""
        w, x, y, z = self.agentview_quat
        forward = -np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        eye = np.asarray(self.agentview_pos)
        return tuple(float(v) for v in eye + forward * (eye[2] / -forward[2]))


def _problem_key(name: str) -> str:
    return name.lower().replace("_", "")


@functools.lru_cache(maxsize=None)
def arenas(path: str = FRAMES_PATH) -> dict:
    """{problem name as in the task table: Arena}."""
    with open(path) as f:
        rows = json.load(f)["problems"]
    out = {}
    for row in rows.values():
        top = np.array([0.0, 0.0, row["table_top"]["top_z_workspace"]])
        name = next(p for p in PROBLEMS if _problem_key(p) == _problem_key(row["problem_class"]))
        cam, wrist = row["agentview"], row["eye_in_hand"]
        out[name] = Arena(
            problem=name, base_pos=tuple(float(v) for v in np.asarray(row["link0"]["pos_workspace"]) - top),
            mount=row["mount"]["n_geoms"] > 0,
            agentview_pos=tuple(float(v) for v in np.asarray(cam["pos_workspace"]) - top),
            agentview_quat=tuple(cam["quat_wxyz"]), agentview_fovy=float(cam["fovy_deg"]),
            wrist_pos=tuple(wrist["pos_in_parent"]), wrist_quat=tuple(wrist["quat_in_parent_wxyz"]),
            wrist_fovy=float(wrist["fovy_deg"]))
    missing = [p for p in PROBLEMS if p not in out]
    if missing:
        raise ValueError(f"{path}: no measured frames for problem type(s) {missing}; rerun "
                         "tests/libero_side/robot_frames_probe.py")
    return out


def arena_of(problem: str) -> Arena:
    table = arenas()
    if problem not in table:
        raise KeyError(f"LIBERO problem type {problem!r} has no arena (known: {sorted(table)})")
    return table[problem]

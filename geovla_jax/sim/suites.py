"""LIBERO's five suites as data: each task's instruction, scene, objects, fixtures, regions and goals.

The facts come from `sim/data/libero_tasks.json` (written from LIBERO's BDDL files by
`python -m geovla_jax.sim.tools.task_table`), in LIBERO's suite order, so task i of a suite here is task i
of LIBERO's suite, with LIBERO's instruction and goal predicates. Horizons are LIBERO's.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import os
import zlib

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
TABLE_PATH = os.path.join(os.path.dirname(__file__), "data", "libero_tasks.json")
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
             "libero_90": 400}
NUM_INITS = 50
MAX_GOALS = 3                # KITCHEN_SCENE8 "put both moka pots on the stove" has three
MAX_STAGES = 4               # goals plus the expert's own steps (opening a closed drawer before filling it)


def episode_pairs(task_ids, episodes_per_task: int) -> list[tuple[int, int]]:
    """(task, initial state) pairs in evaluation order: episode k of a task uses fixed state k % NUM_INITS.

    The one order of every evaluation and of the expert's demos, in MJX and in LIBERO itself (whose init
    files hold the same 50 states per task), so results of the same pair line up across them."""
    return [(int(t), k % NUM_INITS) for t in task_ids for k in range(episodes_per_task)]


class TableError(ValueError):
    """The task table or its sources are missing something; the message names what."""


@functools.lru_cache(maxsize=None)
def load_table(path: str = TABLE_PATH) -> dict:
    """{suite: [task record, ...]} in LIBERO's order (see `tools.task_table.task_record` for the fields)."""
    if not os.path.exists(path):
        raise TableError(f"{path} is missing; write it with "
                         "`python -m geovla_jax.sim.tools.task_table --source=WHEEL`")
    with open(path) as f:
        table = json.load(f)
    missing = [s for s in SUITES if s not in table.get("suites", {})]
    if missing:
        raise TableError(f"{path}: lacks suite(s) {missing}; regenerate it")
    return table["suites"]


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    suite: str
    index: int
    record: dict             # the table's facts (see tools.task_table.task_record)

    @property
    def name(self) -> str:
        return self.record["name"]

    @property
    def instruction(self) -> str:
        return self.record["instruction"]

    @property
    def scene(self) -> str:
        return self.record["scene"]

    @property
    def objects(self) -> dict:
        return self.record["objects"]

    @property
    def fixtures(self) -> dict:
        return self.record["fixtures"]

    @property
    def regions(self) -> dict:
        return self.record["regions"]

    @property
    def init(self) -> list:
        return self.record["init"]

    @property
    def goals(self) -> list:
        """LIBERO's goal atoms [predicate, args...] (all must hold at once)."""
        return self.record["goal"]

    @property
    def moved(self) -> tuple:
        """Objects the goals move (first argument of On / In), in goal order."""
        return tuple(dict.fromkeys(g[1] for g in self.goals if g[0] in ("on", "in") and g[1] in self.objects))

    def __repr__(self):
        return f"Task({self.suite}[{self.index}] {self.instruction!r})"


@functools.lru_cache(maxsize=None)
def _suite(name: str) -> tuple:
    records = load_table()[name]
    return tuple(Task(name, i, r) for i, r in enumerate(records))


def get_suite(name: str) -> list[Task]:
    """The tasks of a suite, in LIBERO's order."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; choose one of {SUITES}")
    return list(_suite(name))


def all_tasks() -> list[Task]:
    return list(itertools.chain.from_iterable(get_suite(s) for s in SUITES))


@functools.lru_cache(maxsize=None)
def scenes() -> dict:
    """{scene: [Task, ...]} over all suites (libero_10 shares its scenes with libero_90)."""
    out: dict = {}
    for t in all_tasks():
        out.setdefault(t.scene, []).append(t)
    return out


def suite_seed(name: str) -> int:
    """Stable seed of a suite's initial states (crc32 of its name)."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF

"""The five LIBERO-like suites as data: per task the objects, the layout, the goals and the instruction.

Every task lives in the one scene of `scene.py`: three free objects (slots 0, 1 = boxes, slot 2 = a
sphere), mocap containers (plate, bowl, basket), a visual stand under a raised container, a sponge mat
under an object, the cabinet with its drawer and the stove with its knob. A task names which of these
take part and where they start (nominal xy; `env.reset` adds the seeded jitter that makes the 50
initial states per task), and its goals as (predicate, a, b) rows. What each suite varies follows
LIBERO (DESIGN §4): spatial = same objects, the target picked out by a spatial relation; object = a
different object into the basket; goal = one fixed layout, different goals; 10 = two goals at once;
90 = many layouts and skills.
"""

from __future__ import annotations

import dataclasses
import itertools
import zlib

import numpy as np

from geovla_jax.sim import predicates, scene

MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
             "libero_90": 400}
NUM_INITS = 50
MAX_GOALS = 2
STAND_HEIGHT = 0.05          # base height of the stand under a raised container (height variation)

COLORS = {"red": (0.85, 0.12, 0.1), "blue": (0.12, 0.25, 0.85), "green": (0.1, 0.65, 0.2),
          "yellow": (0.95, 0.8, 0.1), "black": (0.08, 0.08, 0.08), "white": (0.95, 0.95, 0.95),
          "orange": (0.95, 0.5, 0.1), "purple": (0.55, 0.2, 0.7)}
SHAPES = {"cube": (0.02, 0.02, 0.02), "block": (0.016, 0.03, 0.022), "brick": (0.028, 0.02, 0.014),
          "ball": (0.022, 0.0, 0.0)}
CONTAINERS = ("plate", "bowl", "basket")
# Top of each support's face that an object can start on (container floors; mat; table).
FLOOR_TOP = {"table": 0.0, "plate": 0.01, "bowl": 0.01, "basket": 0.01, "mat": 0.02}


@dataclasses.dataclass(frozen=True)
class Obj:
    color: str
    shape: str
    xy: tuple                       # nominal position, or the support's position when `on` is set
    on: str = "table"               # table | mat | plate | bowl | basket (starting support)

    @property
    def name(self):
        return f"{self.color} {self.shape}"


@dataclasses.dataclass(frozen=True)
class Task:
    suite: str
    index: int
    instruction: str
    goals: tuple                    # ((predicate, a, b), ...) with entity names
    objects: tuple                  # 3 x (Obj | None); slot 2 must be a ball (the sphere geom)
    containers: dict                # container name -> nominal xy (absent ones are hidden)
    stand: str | None = None        # container raised on the stand (height variation)
    drawer: float = 0.0             # initial drawer opening (m)
    knob: float = 0.0               # initial knob angle (rad)

    @property
    def target_object(self) -> int | None:
        """Slot of the first goal's manipulated object (scale/support variations act on it)."""
        a = self.goals[0][1]
        return predicates.ENTITY[a] if a in scene.OBJECT_SLOTS else None

    @property
    def mat_slot(self) -> int | None:
        slots = [i for i, o in enumerate(self.objects) if o is not None and o.on == "mat"]
        return slots[0] if slots else None


# Placement spots on the free part of the table (>= 14 cm apart, clear of the drawer's sweep).
SPOTS = {"A": (-0.07, 0.07), "B": (-0.07, 0.21), "C": (0.07, -0.21), "D": (0.07, -0.07),
         "E": (0.07, 0.07), "F": (0.07, 0.21), "G": (0.21, -0.21), "H": (0.21, -0.07),
         "I": (0.21, 0.07), "J": (0.21, 0.21)}


def _s(*names):
    return tuple(SPOTS[n] for n in names)


def _spatial():
    """Two identical black cubes; the relation in the instruction says which one to move."""
    rel = [  # (relation, target xy, target support, twin xy, ball xy, plate xy, bowl xy)
        ("between the plate and the bowl", (0.07, 0.0), "table", (0.21, 0.21), (-0.07, 0.21), (0.07, -0.17), (0.07, 0.17)),
        ("next to the green ball", (0.21, 0.07), "table", (-0.07, 0.07), (0.21, 0.2), (0.07, -0.21), (0.07, 0.07)),
        ("on the left side of the table", (0.14, -0.22), "table", (0.14, 0.22), (-0.07, 0.07), (0.21, 0.0), (0.04, 0.0)),
        ("on the right side of the table", (0.14, 0.22), "table", (0.14, -0.22), (-0.07, 0.07), (0.21, 0.0), (0.04, 0.0)),
        ("in the front of the table", (0.22, 0.0), "table", (-0.07, 0.07), (0.07, 0.2), (0.07, -0.14), (0.07, 0.05)),
        ("at the back of the table", (-0.07, 0.07), "table", (0.22, 0.0), (0.07, 0.2), (0.07, -0.14), (0.21, 0.18)),
        ("next to the cabinet", (-0.08, -0.17), "table", (0.21, 0.14), (-0.07, 0.21), (0.21, -0.12), (0.07, 0.07)),
        ("next to the stove", (-0.07, 0.21), "table", (0.21, -0.07), (0.21, 0.2), (0.07, -0.18), (0.07, 0.05)),
        ("in the bowl", (0.07, 0.07), "bowl", (0.21, -0.07), (-0.07, 0.21), (0.07, -0.18), (0.07, 0.07)),
        ("on the yellow mat", (0.21, -0.07), "mat", (0.07, 0.21), (-0.07, 0.07), (0.07, -0.17), (0.21, 0.12)),
    ]
    tasks = []
    for i, (phrase, txy, ton, twin, ball, plate, bowl) in enumerate(rel):
        objs = (Obj("black", "cube", txy, ton), Obj("black", "cube", twin), Obj("green", "ball", ball))
        tasks.append(Task("libero_spatial", i, f"pick up the black cube {phrase} and place it on the plate",
                          (("on", "obj0", "plate"),), objs, {"plate": plate, "bowl": bowl}))
    return tasks


def _object():
    """A different object into the basket each task; the basket stands on the stand, the object on the mat."""
    looks = [("red", "cube"), ("blue", "cube"), ("green", "ball"), ("yellow", "block"), ("orange", "brick"),
             ("purple", "cube"), ("white", "ball"), ("black", "block"), ("red", "ball"), ("blue", "brick")]
    others = [("green", "block"), ("yellow", "cube"), ("orange", "ball"), ("white", "cube"), ("purple", "block")]
    layouts = [_s("H", "J", "C", "E"), _s("D", "I", "G", "F"), _s("G", "E", "J", "C"), _s("I", "D", "F", "G")]
    tasks = []
    for i, (color, shape) in enumerate(looks):
        tgt, d1, d2, basket = layouts[i % len(layouts)]
        oc, osh = others[i % len(others)]
        bc, bsh = others[(i + 2) % len(others)]
        if shape == "ball":
            objs = (Obj(oc, osh if osh != "ball" else "cube", d1), Obj(bc, bsh if bsh != "ball" else "block", d2),
                    Obj(color, "ball", tgt, "mat"))
            slot = "obj2"
        else:
            objs = (Obj(color, shape, tgt, "mat"), Obj(oc, osh if osh != "ball" else "cube", d1),
                    Obj(bc, "ball", d2))
            slot = "obj0"
        tasks.append(Task("libero_object", i, f"pick up the {color} {shape} and place it in the basket",
                          (("in", slot, "basket"),), objs, {"basket": basket}, stand="basket"))
    return tasks


GOAL_OBJECTS = (Obj("red", "cube", SPOTS["D"]), Obj("blue", "cube", SPOTS["I"]), Obj("green", "ball", SPOTS["F"]))
GOAL_CONTAINERS = {"plate": SPOTS["G"], "bowl": (0.07, 0.07)}


def _goal():
    """One fixed layout, ten goals."""
    goals = [
        ("open the drawer of the cabinet", (("open", "drawer", ""),)),
        ("turn on the stove", (("turn_on", "knob", ""),)),
        ("put the red cube on the plate", (("on", "obj0", "plate"),)),
        ("put the blue cube in the bowl", (("in", "obj1", "bowl"),)),
        ("put the green ball on the plate", (("on", "obj2", "plate"),)),
        ("put the red cube on top of the cabinet", (("on", "obj0", "cabinet"),)),
        ("put the blue cube on the stove", (("on", "obj1", "stove"),)),
        ("put the green ball in the bowl", (("in", "obj2", "bowl"),)),
        ("put the blue cube on top of the red cube", (("on", "obj1", "obj0"),)),
        ("put the green ball on top of the cabinet", (("on", "obj2", "cabinet"),)),
    ]
    return [Task("libero_goal", i, text, g, GOAL_OBJECTS, dict(GOAL_CONTAINERS)) for i, (text, g) in enumerate(goals)]


def _long():
    """Two goals that must hold together (LIBERO-10 / LIBERO-Long)."""
    objs = (Obj("red", "cube", SPOTS["D"]), Obj("blue", "cube", SPOTS["I"]), Obj("green", "ball", SPOTS["F"]))
    cont = {"plate": SPOTS["G"], "bowl": (0.07, 0.07), "basket": (0.21, 0.2)}
    objs_b = (Obj("red", "cube", SPOTS["D"]), Obj("blue", "cube", SPOTS["H"]), Obj("green", "ball", SPOTS["E"]))
    rows = [
        ("put the red cube in the drawer and close it", (("in", "obj0", "drawer"), ("close", "drawer", "")),
         objs, cont, 0.16, 0.0),
        ("turn on the stove and put the blue cube on it", (("turn_on", "knob", ""), ("on", "obj1", "stove")),
         objs, cont, 0.0, 0.0),
        ("put both the red cube and the blue cube in the basket",
         (("in", "obj0", "basket"), ("in", "obj1", "basket")), objs, cont, 0.0, 0.0),
        ("put the red cube on the plate and the green ball in the bowl",
         (("on", "obj0", "plate"), ("in", "obj2", "bowl")), objs, cont, 0.0, 0.0),
        ("open the drawer and put the blue cube in it", (("open", "drawer", ""), ("in", "obj1", "drawer")),
         objs_b, {"plate": SPOTS["G"], "basket": SPOTS["J"]}, 0.0, 0.0),
        ("put the green ball in the basket and turn on the stove",
         (("in", "obj2", "basket"), ("turn_on", "knob", "")), objs, cont, 0.0, 0.0),
        ("put the blue cube on the stove and the red cube on the plate",
         (("on", "obj1", "stove"), ("on", "obj0", "plate")), objs, cont, 0.0, 0.0),
        ("put the red cube in the bowl and close the drawer", (("in", "obj0", "bowl"), ("close", "drawer", "")),
         objs, cont, 0.16, 0.0),
        ("stack the blue cube on the red cube and put the green ball in the basket",
         (("on", "obj1", "obj0"), ("in", "obj2", "basket")), objs, cont, 0.0, 0.0),
        ("turn off the stove and put the red cube in the basket",
         (("turn_off", "knob", ""), ("in", "obj0", "basket")), objs, cont, 0.0, 1.5),
    ]
    return [Task("libero_10", i, text, g, o, dict(c), drawer=dr, knob=kn)
            for i, (text, g, o, c, dr, kn) in enumerate(rows)]


def _ninety():
    """90 tasks: layouts x colours x skills drawn by a fixed-seed generator (deterministic)."""
    rng = np.random.default_rng(90)
    box_looks = [(c, s) for c in COLORS for s in ("cube", "block", "brick")]
    ball_colors = list(COLORS)
    spot_names = list(SPOTS)
    tasks, seen = [], set()
    verbs = {"plate": "on the plate", "bowl": "in the bowl", "basket": "in the basket",
             "cabinet": "on top of the cabinet", "stove": "on the stove", "drawer": "in the drawer"}
    while len(tasks) < 90:
        spots = [SPOTS[n] for n in rng.permutation(spot_names)[:6]]
        i0, i1 = rng.choice(len(box_looks), 2, replace=False)
        b0, b1 = box_looks[i0], box_looks[i1]
        bc = ball_colors[rng.integers(len(ball_colors))]
        objs = (Obj(*b0, spots[0]), Obj(*b1, spots[1]), Obj(bc, "ball", spots[2]))
        present = [c for c, keep in zip(CONTAINERS, rng.random(3) < 0.7) if keep] or ["plate"]
        cont = {c: spots[3 + k] for k, c in enumerate(present)}
        skill = rng.choice(["place", "place", "place", "drawer", "knob", "stack"])
        drawer, knob = 0.0, 0.0
        if skill == "place":
            slot = int(rng.integers(3))
            dest = rng.choice(list(cont) + ["cabinet", "stove", "drawer"])
            drawer = 0.16 if dest == "drawer" else 0.0
            pred = "on" if dest in ("plate", "cabinet", "stove") else "in"
            text = f"put the {objs[slot].name} {verbs[dest]}"
            goals = ((pred, scene.OBJECT_SLOTS[slot], str(dest)),)
        elif skill == "stack":
            top = int(rng.integers(3))
            base = int(rng.choice([k for k in (0, 1) if k != top]))
            text = f"stack the {objs[top].name} on the {objs[base].name}"
            goals = (("on", scene.OBJECT_SLOTS[top], scene.OBJECT_SLOTS[base]),)
        elif skill == "drawer":
            opening = bool(rng.integers(2))
            drawer = 0.0 if opening else 0.16
            text = f"{'open' if opening else 'close'} the drawer of the cabinet"
            goals = (("open" if opening else "close", "drawer", ""),)
        else:
            on = bool(rng.integers(2))
            knob = 0.0 if on else 1.5
            text = f"turn {'on' if on else 'off'} the stove"
            goals = (("turn_on" if on else "turn_off", "knob", ""),)
        if text in seen or objs[0].name == objs[1].name:
            continue
        seen.add(text)
        tasks.append(Task("libero_90", len(tasks), text, goals, objs, cont, drawer=drawer, knob=knob))
    return tasks


_BUILDERS = {"libero_spatial": _spatial, "libero_object": _object, "libero_goal": _goal,
             "libero_10": _long, "libero_90": _ninety}
SUITES = tuple(_BUILDERS)
_CACHE: dict = {}


def get_suite(name: str) -> list[Task]:
    """The tasks of a suite (each has `.instruction`, `.goals`, ...)."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown suite {name!r}; choose one of {SUITES}")
    if name not in _CACHE:
        _CACHE[name] = _BUILDERS[name]()
    return _CACHE[name]


def suite_seed(name: str) -> int:
    """Stable seed of a suite's initial states (crc32 of its name)."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def all_tasks():
    return list(itertools.chain.from_iterable(get_suite(s) for s in SUITES))

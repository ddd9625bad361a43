"""From LIBERO task facts to a scene's model spec and per-task numpy tables (the data `env.reset` reads).

    spec = layout.scene_spec("KITCHEN_SCENE3")                  # what the scene's one model holds
    tables = layout.task_tables(spec, index, tasks)              # TaskTables, each field [T, ...]

Entities are the scene's fixtures then its objects. Each is placed as its task's `(:init ...)` says:
on a table region (xy uniform in the BDDL ranges, yaw uniform in its yaw range), or attached to an
owner entity (on top of an object, in a drawer, on a cabinet top, on the stove's cook region), or
absent from that task. The objects a task's goals move ride in the free slots (in goal order); the
others are static. Goals become rows of (kind, slot, object, region box in its owner's body frame,
articulation) in the order the expert does them: a drawer is opened before something goes in and
closed after (an opening LIBERO's goals leave implicit is added as a row that success ignores), a
support is moved before something is stacked on it.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import numpy as np

from geovla_jax.sim import arenas, fixtures, objects, scene, suites

PLACE_ABSENT, PLACE_TABLE, PLACE_ATTACHED = 0, 1, 2
GOAL_NONE, GOAL_ON, GOAL_IN, GOAL_OPEN, GOAL_CLOSE = 0, 1, 2, 3, 4
MAX_RANGES = 4
SPREAD = 0.12            # m between the place points of two goals into the same region / onto one object


@flax.struct.dataclass
class TaskTables:
    """Per-task tables of one scene, each field [T, ...] over its tasks (`task_tables`: numpy, which
    variations edit in place); env's reset takes one row per world (jax arrays in EnvState.task, and a
    field loses its leading axis under vmap). Entities (E) are the scene's fixtures (X), then its objects
    (O); A articulations, F slots of P boxes, G = suites.MAX_STAGES goal rows."""
    ent_kind: jax.Array       # [T, E] int32 PLACE_ABSENT / PLACE_TABLE / PLACE_ATTACHED
    ent_ranges: jax.Array     # [T, E, MAX_RANGES, 4] table boxes (x0, y0, x1, y1) an entity's xy is drawn in
    ent_nranges: jax.Array    # [T, E] int32 how many of those boxes are real
    ent_yaw: jax.Array        # [T, E, 2] its yaw range (lo, hi)
    ent_owner: jax.Array      # [T, E] int32 entity an attached one rests on / in (-1: none)
    ent_local: jax.Array      # [T, E, 3] its place point in the owner's frame
    ent_art: jax.Array        # [T, E] int32 articulation it moves with (an object in a drawer; -1: none)
    ent_jitter: jax.Array     # [T, E] m of uniform xy jitter about that place point
    ent_dz: jax.Array         # [T, E] m the entity is raised (on the height variation's stand)
    ent_height: jax.Array     # [T, E] height of its model (what travel must clear)
    ent_half: jax.Array       # [T, E, 2] half extents (x, y) of its footprint (`footprint`)
    art_init: jax.Array       # [T, A, 2] range (lo, hi) of each articulation's initial joint value
    obj_slot: jax.Array       # [T, O] int32 slot an object rides in (-1: static)
    obj_top: jax.Array        # [T, O] height of its top surface above its origin (On goals)
    slot_obj: jax.Array       # [T, F] int32 object in each slot (-1: none; the slot is parked)
    slot_size: jax.Array      # [T, F, P, 3] half sizes of the slot's boxes (its object's parts, spares tiny)
    slot_pos: jax.Array       # [T, F, P, 3] their positions in the slot body
    slot_rgba: jax.Array      # [T, F, P, 4] their colours
    slot_grasp: jax.Array     # [T, F, 3] grasp point in the slot body's frame
    slot_grip: jax.Array      # [T, F] finger opening when grasping it
    slot_rim: jax.Array       # [T, F, 2] its walls' mid-planes (x, y) for a rim grasp (0: grasp at slot_grasp)
    slot_rim_walls: jax.Array  # [T, F, 4] bool: which walls (+x, -x, +y, -y) a rim grasp may take
    slot_ipos: jax.Array      # [T, F, 3] the slot body's centre of mass (its first part's centre)
    stand_obj: jax.Array      # [T] int32 object standing on the stand (-1: no stand)
    stand_half: jax.Array     # [T, 3] the stand's half sizes
    goal_kind: jax.Array      # [T, G] int32 GOAL_NONE / ON / IN / OPEN / CLOSE, rows in the expert's order
    goal_is_goal: jax.Array   # [T, G] bool one of LIBERO's goals (success needs it), not an added opening
    goal_slot: jax.Array      # [T, G] int32 slot of the object a pick-and-place row moves
    goal_obj: jax.Array       # [T, G] int32 object an On(a, object) row puts it on
    goal_body: jax.Array      # [T, G] int32 body whose frame holds an In row's region (0: world, a table)
    goal_centre: jax.Array    # [T, G, 2] that region's box: centre (x, y) in the body's frame
    goal_half: jax.Array      # [T, G, 2] and half extents
    goal_floor: jax.Array     # [T, G] height of the region's floor in that frame
    goal_place: jax.Array     # [T, G, 3] where the expert puts the object (reset moves table ones to free spots)
    goal_front: jax.Array     # [T, G] bool the region is reached from the fixture's front
    goal_art: jax.Array       # [T, G] int32 articulation of an open / close row
    cam_yaw: jax.Array        # [T] camera yaw about the scene centre, degrees (the camera variation)
    clear_z: jax.Array        # [T] top of the tallest static thing: 0 here, set per world at reset


class LayoutError(ValueError):
    """A task the scene builder cannot express; the message names the task and the fact."""


def _where(task) -> str:
    return f"{task.suite}[{task.index}] {task.name}"


@functools.lru_cache(maxsize=None)
def scene_spec(name: str, max_geom_pairs: int = 6, robot: str = "hand") -> scene.SceneSpec:
    """The model of one LIBERO scene: the union of its tasks' fixtures and objects, enough free slots, and
    the robot (with the Panda: its base where LIBERO's problem type puts it, arenas.py)."""
    tasks = suites.scenes()[name]
    problems = {t.record.get("problem", "") for t in tasks}
    if len(problems) != 1:
        raise LayoutError(f"scene {name}: its tasks span LIBERO problem types {sorted(problems)}")
    arena = arenas.arena_of(problems.pop()) if robot == "panda" else None
    tables, fixture_list, object_list = set(), {}, {}
    for t in tasks:
        for inst, cat in t.fixtures.items():
            if cat in fixtures.TABLES:
                tables.add(cat)
            elif cat not in fixtures.FIXTURES:
                raise LayoutError(f"{_where(t)}: fixture category {cat!r} is not modelled (sim/fixtures.py)")
            elif fixture_list.setdefault(inst, cat) != cat:
                raise LayoutError(f"{_where(t)}: {inst!r} is a {cat}, another task of {name} says {fixture_list[inst]}")
        for inst, cat in t.objects.items():
            if cat not in objects.CATEGORIES:
                raise LayoutError(f"{_where(t)}: object category {cat!r} is not modelled (sim/objects.py)")
            if object_list.setdefault(inst, cat) != cat:
                raise LayoutError(f"{_where(t)}: {inst!r} is a {cat}, another task of {name} says {object_list[inst]}")
    if len(tables) != 1:
        raise LayoutError(f"scene {name}: expected one table-like fixture, got {sorted(tables)}")
    moved = {o for t in tasks for o in t.moved}
    slots = max(1, max(len(t.moved) for t in tasks))           # one inert slot if nothing moves
    parts = max([len(objects.CATEGORIES[object_list[o]].parts) for o in moved] or [1])
    return scene.SceneSpec(name=name, table=tables.pop(), fixtures=tuple(fixture_list.items()),
                           objects=tuple(object_list.items()), slots=slots, slot_parts=parts,
                           max_geom_pairs=max_geom_pairs, robot=robot,
                           base_pos=arena.base_pos if arena else (0.0, 0.0, 0.0), mount=arena.mount if arena else True)


def expert_order(task) -> list:
    """Stages [(atom, is_goal)] in an order that achieves every goal: LIBERO's goals, plus an opening of
    a closed drawer / microwave door before something goes in when no goal opens it."""
    goals = [tuple(g) for g in task.goals]
    regions = task.regions

    def dest_owner(g):          # the object a pick-and-place goal puts its object on / into
        if g[0] not in ("on", "in"):
            return None
        b = g[2]
        return b if b in task.objects else regions.get(b, {}).get("target")

    def access(g):              # the (Open ...) argument that must hold before g's object can go in
        r = regions.get(g[2]) if g[0] == "in" else None
        if r is None or r["target"] not in task.fixtures:
            return None
        art = fixtures.FIXTURES[task.fixtures[r["target"]]].region_access.get(r["name"])
        if art is None:
            return None
        model = fixtures.FIXTURES[task.fixtures[r["target"]]]
        return r["target"] if art == model.default_joint else g[2]

    stages = [(g, True) for g in goals]
    opened = {a[1] for a in task.init if a[0] == "open"} | {g[1] for g in goals if g[0] == "open"}
    for g in goals:
        need = access(g)
        if need is not None and need not in opened:
            stages.append((("open", need), False))
            opened.add(need)
    after = {i: set() for i in range(len(stages))}          # i must come after every j in after[i]
    for i, (gi, _) in enumerate(stages):
        for j, (gj, _) in enumerate(stages):
            if i == j:
                continue
            if gi[0] in ("on", "in") and gj[0] in ("on", "in") and dest_owner(gi) == gj[1]:
                after[i].add(j)                             # stack on a support only once it has moved
            if gi[0] == "in" and gj[0] == "open" and gj[1] in (gi[2], access(gi)):
                after[i].add(j)                             # open a drawer / door before putting something in
            if gi[0] == "close" and gj[0] == "in" and gi[1] in (gj[2], access(gj)):
                after[i].add(j)                             # close it after
    order, done = [], set()
    while len(order) < len(stages):
        ready = [i for i in range(len(stages)) if i not in done and after[i] <= done]
        if not ready:
            raise LayoutError(f"{_where(task)}: goals {goals} depend on each other in a cycle")
        order.append(ready[0])
        done.add(ready[0])
    return [stages[i] for i in order]


def _entity_names(spec):
    return [n for n, _ in spec.fixtures] + [n for n, _ in spec.objects]


def _category_of(spec):
    return dict(spec.fixtures) | dict(spec.objects)


def model_of(spec, name):
    cat = _category_of(spec)[name]
    return fixtures.FIXTURES[cat] if cat in fixtures.FIXTURES else objects.CATEGORIES[cat]


def region_of(spec, index, owner: str, region: str):
    """(owner entity, Region, articulation index or -1, owner body id) of a model region."""
    model = model_of(spec, owner)
    if region not in model.regions:
        raise LayoutError(f"scene {spec.name}: {owner} ({_category_of(spec)[owner]}) has no region {region!r}; "
                          f"modelled: {sorted(model.regions)}")
    names = _entity_names(spec)
    art_name = getattr(model, "region_body", {}).get(region)
    if art_name is not None:
        a = index.art_names.index((owner, art_name))
        return names.index(owner), model.regions[region], a, int(index.art_body[a])
    is_fixture = owner in dict(spec.fixtures)
    body = index.fixture_body[names.index(owner)] if is_fixture else index.object_body[names.index(owner) - len(spec.fixtures)]
    return names.index(owner), model.regions[region], -1, int(body)


def articulation_of(spec, index, task, arg: str) -> int:
    """Index of the articulation an (Open / Close / Turnon / Turnoff ARG) acts on."""
    if arg in task.fixtures:
        owner, art = arg, fixtures.FIXTURES[task.fixtures[arg]].default_joint
    else:
        r = task.regions.get(arg)
        owner = r["target"] if r else None
        art = fixtures.FIXTURES[task.fixtures[owner]].region_body.get(r["name"]) if owner in task.fixtures else None
    if art is None or (owner, art) not in index.art_names:
        raise LayoutError(f"{_where(task)}: {arg!r} names no drawer, door or knob")
    return index.art_names.index((owner, art))


def footprint(model) -> tuple:
    """Half extents (x, y) of a model's footprint about its origin (conservative: the farther side)."""
    far = np.zeros(2)
    for p in model.parts:
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        ext = np.abs(np.array([[c, -s], [s, c]])) @ np.array(p.size[:2])
        far = np.maximum(far, np.abs(np.array(p.pos[:2])) + ext)
    return tuple(far)


def _slot_look(cat: str, parts: int):
    """Per-part size, position and colour of a category in a slot of `parts` boxes (spares hidden inside)."""
    model = objects.CATEGORIES[cat]
    size = np.full((parts, 3), 1e-3, np.float32)
    pos = np.tile(np.array([0, 0, 2e-3], np.float32), (parts, 1))
    rgba = np.zeros((parts, 4), np.float32)
    for k, p in enumerate(model.parts):
        size[k], pos[k], rgba[k] = p.size, p.pos, p.rgba
    rgba[len(model.parts):] = model.parts[0].rgba
    return size, pos, rgba


def task_tables(spec: scene.SceneSpec, index: scene.SceneIndex, tasks) -> TaskTables:
    """Numpy tables [T, ...] of `tasks` (all of scene `spec`); see the module docstring."""
    T, X, O = len(tasks), len(spec.fixtures), len(spec.objects)
    E, A, F, P, G = X + O, len(index.art_names), spec.slots, spec.slot_parts, suites.MAX_STAGES
    names = _entity_names(spec)
    f32 = np.float32
    out = TaskTables(
        ent_kind=np.zeros((T, E), np.int32), ent_ranges=np.zeros((T, E, MAX_RANGES, 4), f32),
        ent_nranges=np.ones((T, E), np.int32), ent_yaw=np.zeros((T, E, 2), f32),
        ent_owner=np.full((T, E), -1, np.int32), ent_local=np.zeros((T, E, 3), f32),
        ent_art=np.full((T, E), -1, np.int32), ent_jitter=np.zeros((T, E), f32), ent_dz=np.zeros((T, E), f32),
        ent_height=np.zeros((T, E), f32), ent_half=np.zeros((T, E, 2), f32),
        art_init=np.zeros((T, A, 2), f32),
        obj_slot=np.full((T, O), -1, np.int32), obj_top=np.zeros((T, O), f32),
        slot_obj=np.full((T, F), -1, np.int32), slot_size=np.zeros((T, F, P, 3), f32),
        slot_pos=np.zeros((T, F, P, 3), f32), slot_rgba=np.zeros((T, F, P, 4), f32),
        slot_grasp=np.zeros((T, F, 3), f32), slot_grip=np.full((T, F), 0.02, f32),
        slot_rim=np.zeros((T, F, 2), f32), slot_rim_walls=np.ones((T, F, 4), bool),
        slot_ipos=np.zeros((T, F, 3), f32),
        stand_obj=np.full((T,), -1, np.int32), stand_half=np.full((T, 3), 1e-3, f32),
        goal_kind=np.zeros((T, G), np.int32), goal_is_goal=np.zeros((T, G), bool),
        goal_slot=np.zeros((T, G), np.int32), goal_obj=np.zeros((T, G), np.int32),
        goal_body=np.zeros((T, G), np.int32), goal_centre=np.zeros((T, G, 2), f32), goal_half=np.zeros((T, G, 2), f32),
        goal_floor=np.zeros((T, G), f32), goal_place=np.zeros((T, G, 3), f32), goal_front=np.zeros((T, G), bool),
        goal_art=np.zeros((T, G), np.int32),
        cam_yaw=np.zeros((T,), f32), clear_z=np.zeros((T,), f32),
    )
    for t, task in enumerate(tasks):
        if task.scene != spec.name:
            raise LayoutError(f"{_where(task)} belongs to scene {task.scene}, not {spec.name}")
        moved = task.moved
        if len(moved) > F:
            raise LayoutError(f"{_where(task)} moves {len(moved)} objects; scene {spec.name} has {F} slots")
        for a, (owner, art_name) in enumerate(index.art_names):
            lo = fixtures.FIXTURES[dict(spec.fixtures)[owner]].articulations[art_name].range[0]
            out.art_init[t, a] = (lo, lo)
        for atom in task.init:
            pred, args = atom[0], atom[1:]
            if pred in ("open", "turnon"):
                a = articulation_of(spec, index, task, args[0])
                owner, art_name = index.art_names[a]
                out.art_init[t, a] = fixtures.FIXTURES[dict(spec.fixtures)[owner]].articulations[art_name].open_init
            elif pred in ("on", "in"):
                _record_placement(out, t, task, spec, index, names, *args)
        for e, name in enumerate(names):
            present = name in task.fixtures or name in task.objects
            if present and out.ent_kind[t, e] == PLACE_ABSENT:
                raise LayoutError(f"{_where(task)}: {name} has no (On {name} ...) / (In ...) in :init")
            out.ent_height[t, e] = model_of(spec, name).height
            out.ent_half[t, e] = footprint(model_of(spec, name))
        for k, obj in enumerate(moved):
            o = names.index(obj) - X
            out.obj_slot[t, o], out.slot_obj[t, k] = k, o
            model = objects.CATEGORIES[task.objects[obj]]
            out.slot_size[t, k], out.slot_pos[t, k], out.slot_rgba[t, k] = _slot_look(task.objects[obj], P)
            out.slot_grasp[t, k], out.slot_grip[t, k] = model.grasp, model.grip
            out.slot_rim[t, k], out.slot_rim_walls[t, k] = model.rim, model.rim_walls
            out.slot_ipos[t, k] = model.parts[0].pos
        for o, (name, cat) in enumerate(spec.objects):
            out.obj_top[t, o] = objects.CATEGORIES[cat].top
        _goals(out, t, task, spec, index, names)
    return out


def _record_placement(out, t, task, spec, index, names, obj, where):
    """Write where an (On obj where) / (In obj where) init atom puts `obj` into row t (initial_state samples it)."""
    e = names.index(obj)
    region = task.regions.get(where)
    if region is not None and region["ranges"]:                         # a table region
        ranges = region["ranges"][:MAX_RANGES]
        out.ent_kind[t, e] = PLACE_TABLE
        out.ent_ranges[t, e, :len(ranges)] = ranges
        out.ent_nranges[t, e] = len(ranges)
        out.ent_yaw[t, e] = region["yaw"] or (0.0, 0.0)
    elif where in task.objects:                                          # on top of another object
        out.ent_kind[t, e] = PLACE_ATTACHED
        out.ent_owner[t, e] = names.index(where)
        out.ent_local[t, e] = (0.0, 0.0, objects.CATEGORIES[task.objects[where]].top)
        out.ent_jitter[t, e] = 0.005
    elif region is not None:                                             # a part of a fixture / object
        owner, reg, art, _ = region_of(spec, index, region["target"], region["name"])
        out.ent_kind[t, e] = PLACE_ATTACHED
        out.ent_owner[t, e], out.ent_art[t, e] = owner, art
        out.ent_local[t, e] = reg.place_point
        out.ent_jitter[t, e] = 0.005
    else:
        raise LayoutError(f"{_where(task)}: cannot place {obj} at {where!r}")


def _goals(out, t, task, spec, index, names):
    X = len(spec.fixtures)
    stages = expert_order(task)
    if len(task.goals) > suites.MAX_GOALS or len(stages) > suites.MAX_STAGES:
        raise LayoutError(f"{_where(task)} has {len(task.goals)} goals / {len(stages)} stages; the limits are "
                          f"MAX_GOALS={suites.MAX_GOALS}, MAX_STAGES={suites.MAX_STAGES}")
    goals = [atom for atom, _ in stages]
    dests = [g[2] for g in goals if g[0] in ("on", "in")]
    for g, (atom, is_goal) in enumerate(stages):
        out.goal_is_goal[t, g] = is_goal
        pred, args = atom[0], atom[1:]
        if pred in ("open", "close", "turnon", "turnoff"):
            out.goal_kind[t, g] = GOAL_OPEN if pred in ("open", "turnon") else GOAL_CLOSE
            out.goal_art[t, g] = articulation_of(spec, index, task, args[0])
            continue
        a, b = args
        out.goal_slot[t, g] = task.moved.index(a)
        prev = sum(1 for gg in goals[:g] if gg[0] in ("on", "in") and gg[2] == b)
        share = (prev - (dests.count(b) - 1) / 2) * SPREAD          # side by side along the region's x
        if b in task.objects:                                             # On(a, object)
            out.goal_kind[t, g] = GOAL_ON
            out.goal_obj[t, g] = names.index(b) - X
            out.goal_place[t, g] = (share, 0.0, objects.CATEGORIES[task.objects[b]].top)
            continue
        region = task.regions[b]
        if region["target"] in task.moved:
            raise LayoutError(f"{_where(task)}: {b!r} belongs to {region['target']}, which a goal also moves")
        out.goal_kind[t, g] = GOAL_IN
        if region["ranges"]:                                              # a table region
            x0, y0, x1, y1 = region["ranges"][0]
            centre, half, floor, body, front = ((x0 + x1) / 2, (y0 + y1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2), 0.0, 0, False
            place = (centre[0] + share, centre[1], 0.0)
        else:
            _, reg, _, body = region_of(spec, index, region["target"], region["name"])
            centre, half, floor, front = reg.centre[:2], reg.half[:2], reg.floor, reg.front
            px, py, pz = reg.place_point
            place = (px + share, py, pz)
        out.goal_body[t, g] = body
        out.goal_centre[t, g], out.goal_half[t, g], out.goal_floor[t, g] = centre, half, floor
        out.goal_place[t, g], out.goal_front[t, g] = place, front

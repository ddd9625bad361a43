"""MJCF builder: one MJX model per LIBERO scene (docs/architecture.md §4).

Why one model per scene: MJX compiles a step per model *structure* (tens of seconds on CPU). LIBERO's
130 tasks use 22 scenes (KITCHEN_SCENE1-10, LIVING_ROOM_SCENE1-6, STUDY_SCENE1-4 for libero_90 and
libero_10, one layout each for libero_spatial / object / goal); the tasks of a scene differ only in
per-world data: which objects are present and where (mocap poses, free-joint qpos), which object the
free slots hold (slot geom sizes, positions and colours), joint positions, goals and instruction.

Bodies of a scene:
  hand       6-DoF Cartesian gripper (slides x, y, z; hinges yaw, pitch, roll) with two slide fingers
  fixtures   a static root per fixture (per-world pose from its BDDL region), articulated parts as
             child bodies with a slide (drawer) or hinge (microwave door, stove knob) joint
  objects    a static mocap body per object instance, baked from its category (objects.py)
  slots      `slots` free bodies of `slot_parts` boxes each; per world a slot takes the look of the
             object a goal moves (whose static body is then hidden below the table)
  stand      a mocap box for the height variation
Contact classes by contype/conaffinity, so only slot objects are ever tested against anything:
  SURFACE (table, fixture boards and trays, static objects' colliding box): contype 2, conaffinity 0
  OBJECT  (slot objects' colliding box):                                  contype 1, conaffinity 3
  VISUAL  (everything else):                                              contype 0, conaffinity 0
MJX's broad phase keeps the nearest `max_geom_pairs` pairs per geom-type group (the table plane is
never culled). On CPU `env.get_core` switches the mass matrix to sparse (see env.py).

With `robot="panda"` (SceneSpec.robot) the hand is replaced by LIBERO's Panda on its per-problem base
(panda.py, arenas.py), stepped at 2 ms under OSC_POSE (osc.py): slot objects are then held by finger
friction alone (no weld; every slot box collides with the fingers, the visual ones as GRASPABLE), and
only drawer / door handles and the knob keep their connect constraint (to the gripper body), because
their fixtures have no colliding handle geometry to pull on (docs/architecture.md §8).

Grasping with the Cartesian hand (documented simplification): the fingers are actuated but do not collide. A grasp is an MJX
equality constraint toggled per world by the environment when the gripper closes near a grasp point:
a `weld` to a slot object, whose relative pose the environment writes at the moment of grasping (so
nothing jumps and a carried object keeps its orientation), or a `connect` to a drawer / door / knob
handle (the joint keeps the part's orientation). MuJoCo solves the constraint force like any other,
so carried objects collide, and articulated parts move by their joints.

World frame = LIBERO's table frame (x towards the camera, z up, the table top at z = 0; LIBERO's robot
base stands at x = -0.66); it is the "base" frame of observations.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from geovla_jax.sim import fixtures, objects, panda

SURFACE = dict(contype="2", conaffinity="0")
OBJECT = dict(contype="1", conaffinity="3")
VISUAL = dict(contype="0", conaffinity="0")
GRASPABLE = dict(contype="4", conaffinity="0")   # touched by the Panda's fingers only (panda.GRIPPER)
ROBOTS = ("hand", "panda")

TIMESTEP = 0.01          # s; 5 substeps per 20 Hz control step
FINGER_OPEN = 0.04       # m, each finger's slide position when open
HIDDEN_Z = -1.0          # static bodies parked below the table take no part in the scene
SLOT_MASS = 0.2          # kg, every slot object (carried by a constraint, so mass barely matters)


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What a scene model holds (derived from its tasks by `layout.scene_spec`)."""
    name: str
    table: str                      # table category (its colour)
    fixtures: tuple                 # ((instance name, category), ...) without the table
    objects: tuple                  # ((instance name, category), ...)
    slots: int                      # free bodies
    slot_parts: int                 # boxes per slot
    max_geom_pairs: int = 6
    robot: str = "hand"             # "hand" (the Cartesian hand) or "panda" (LIBERO's robot)
    base_pos: tuple = (0.0, 0.0, 0.0)   # the Panda's link0 (arenas.py); unused by the hand
    mount: bool = True              # the Panda stands on a RethinkMount

    def __post_init__(self):
        if self.robot not in ROBOTS:
            raise ValueError(f"SceneSpec.robot must be one of {ROBOTS}, got {self.robot!r}")


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _geom(parent, name, gtype, size, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1), cls=VISUAL, yaw=0.0, **extra):
    attrs = dict(name=name, type=gtype, size=_fmt(size), pos=_fmt(pos), rgba=_fmt(rgba), **cls)
    if yaw:
        attrs["quat"] = _fmt((np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))
    attrs.update({k: str(v) for k, v in extra.items()})
    return ET.SubElement(parent, "geom", attrs)


def _parts(body, prefix, parts, collide_cls=SURFACE):
    for k, p in enumerate(parts):
        _geom(body, f"{prefix}/{k}", "box", p.size, p.pos, p.rgba, collide_cls if p.collide else VISUAL, yaw=p.yaw)


def _gripper(world):
    """6-DoF Cartesian hand (3 slides + 3 hinges) with two actuated slide fingers."""
    hand = ET.SubElement(world, "body", dict(name="hand", pos="0 0 0", gravcomp="1"))
    ET.SubElement(hand, "inertial", dict(pos="0 0 0.05", mass="1", diaginertia="0.01 0.01 0.01"))
    for name, jtype, axis in (("ee_x", "slide", "1 0 0"), ("ee_y", "slide", "0 1 0"),
                              ("ee_z", "slide", "0 0 1"), ("ee_yaw", "hinge", "0 0 1"),
                              ("ee_pitch", "hinge", "0 1 0"), ("ee_roll", "hinge", "1 0 0")):
        extra = dict(damping="60") if jtype == "slide" else dict(damping="1", armature="0.02")
        ET.SubElement(hand, "joint", dict(name=name, type=jtype, axis=axis, limited="false", **extra))
    grey = (0.25, 0.25, 0.28, 1)
    _geom(hand, "palm", "box", (0.012, 0.055, 0.012), (0, 0, 0.06), grey)
    _geom(hand, "wrist", "box", (0.015, 0.015, 0.03), (0, 0, 0.1), grey)
    for side, sign in (("left", 1), ("right", -1)):
        finger = ET.SubElement(hand, "body", dict(name=f"finger_{side}", pos="0 0 0", gravcomp="1"))
        ET.SubElement(finger, "inertial", dict(pos="0 0 0.02", mass="0.05", diaginertia="1e-4 1e-4 1e-4"))
        ET.SubElement(finger, "joint", dict(name=f"finger_{side}", type="slide", axis=f"0 {sign} 0",
                                            range=f"0 {FINGER_OPEN + 0.005}", damping="2"))
        _geom(finger, f"finger_{side}", "box", (0.01, 0.005, 0.03), (0, sign * 0.005, 0.025), grey)


def art_body(fixture: str, art: str) -> str:
    return f"{fixture}/{art}"


def _fixture(world, name, model: fixtures.FixtureModel):
    # Not a mocap body: MJX places a mocap body's children from its compiled pose, so the root's pose
    # is per-world `body_pos` / `body_quat` instead (env.Core.world_model), which the children follow.
    root = ET.SubElement(world, "body", dict(name=name, pos=_fmt((0, 0, HIDDEN_Z))))
    _parts(root, name, model.parts)
    for art_name, art in model.articulations.items():
        child = ET.SubElement(root, "body", dict(name=art_body(name, art_name), pos=_fmt(art.pos)))
        ET.SubElement(child, "inertial", dict(pos="0 0 0.02", mass="0.3" if art.kind == "slide" else "0.1",
                                              diaginertia="2e-3 2e-3 2e-3"))
        ET.SubElement(child, "joint", dict(name=art_body(name, art_name), type=art.kind, axis=_fmt(art.axis),
                                           range=_fmt(art.range), damping=str(art.damping), armature="0.01"))
        _parts(child, art_body(name, art_name), art.parts)


def build_mjcf(spec: SceneSpec) -> str:
    """The scene as an MJCF string."""
    is_panda = spec.robot == "panda"
    root = ET.Element("mujoco", dict(model=f"libero_{spec.name}"))
    ET.SubElement(root, "compiler", dict(angle="radian", autolimits="true"))
    if is_panda:
        ET.SubElement(root, "option", panda.option_attrs(iterations=PANDA_ITERATIONS))
    else:
        ET.SubElement(root, "option", dict(timestep=str(TIMESTEP), iterations="6", ls_iterations="8",
                                           gravity="0 0 -9.81"))
    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", dict(name="max_geom_pairs", data=str(spec.max_geom_pairs)))
    table_rgba = fixtures.TABLES[spec.table]
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "material", dict(name="table_mat", rgba=_fmt(table_rgba)))  # mjx.ray needs one
    world = ET.SubElement(root, "worldbody")
    _geom(world, "table", "plane", (3, 3, 0.05), (0, 0, 0), table_rgba, SURFACE)
    if is_panda:
        panda.attach(root, world, base_pos=spec.base_pos, mount=spec.mount)
    else:
        _gripper(world)
    for name, category in spec.fixtures:
        _fixture(world, name, fixtures.FIXTURES[category])
    for name, category in spec.objects:
        body = ET.SubElement(world, "body", dict(name=name, mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
        _parts(body, name, objects.CATEGORIES[category].parts)
    for k in range(spec.slots):
        body = ET.SubElement(world, "body", dict(name=f"slot{k}", pos=_fmt((2.0 + 0.3 * k, 0, 0.05))))
        ET.SubElement(body, "inertial", dict(pos="0 0 0.03", mass=str(SLOT_MASS), diaginertia="2e-4 2e-4 2e-4"))
        ET.SubElement(body, "joint", dict(name=f"slot{k}", type="free", damping="0.002"))
        for p in range(spec.slot_parts):
            cls = OBJECT if p == 0 else (GRASPABLE if is_panda else VISUAL)
            _geom(body, f"slot{k}/{p}", "box", (0.01, 0.01, 0.01), (0, 0, 0.01), (0.5, 0.5, 0.5, 1), cls,
                  **(dict(friction="1 0.01 0.001") if p == 0 else {}))
    stand = ET.SubElement(world, "body", dict(name="stand", mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
    _geom(stand, "stand", "box", (0.05, 0.05, 0.01), (0, 0, 0), (0.45, 0.45, 0.5, 1))
    equality = ET.SubElement(root, "equality")
    holder = grip_body_name(spec)
    if not is_panda:
        for k in range(spec.slots):
            ET.SubElement(equality, "weld", dict(name=f"grasp_slot{k}", body1="hand", body2=f"slot{k}", active="false"))
    for name, category in spec.fixtures:
        for art_name in fixtures.FIXTURES[category].articulations:
            ET.SubElement(equality, "connect", dict(name=f"grasp_{art_body(name, art_name)}", body1=holder,
                                                    body2=art_body(name, art_name), anchor="0 0 0", active="false"))
    if is_panda:
        return ET.tostring(root, encoding="unicode")
    actuator = ET.SubElement(root, "actuator")
    for joint, kp in (("ee_x", 800), ("ee_y", 800), ("ee_z", 800), ("ee_yaw", 20), ("ee_pitch", 20),
                      ("ee_roll", 20), ("finger_left", 100), ("finger_right", 100)):
        ET.SubElement(actuator, "position", dict(name=joint, joint=joint, kp=str(kp)))
    return ET.tostring(root, encoding="unicode")


def grip_body_name(spec: SceneSpec) -> str:
    """The body a handle's connect constraint holds on to: the hand, or the Panda's gripper."""
    return panda.PREFIX + "right_gripper" if spec.robot == "panda" else "hand"


# The grasp point in the holder's frame: the hand's origin, or the Panda's grip site (0.097 m along the
# gripper body's z, panda.py).
GRIP_POINT = {"hand": (0.0, 0.0, 0.0), "panda": (0.0, 0.0, 0.097)}
PANDA_ITERATIONS = 10


def load_model(spec: SceneSpec) -> mujoco.MjModel:
    """Compile the scene; a handle's connect anchors the grasp point (GRIP_POINT) to the handle point."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(spec))
    for name, category in spec.fixtures:
        for art_name, art in fixtures.FIXTURES[category].articulations.items():
            eq = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{art_body(name, art_name)}")
            model.eq_data[eq, 0:3] = GRIP_POINT[spec.robot]
            model.eq_data[eq, 3:6] = art.handle
    return model


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Ids and addresses the environment, predicates and expert read (static numpy ints)."""
    arm_qpos: np.ndarray          # [6] x, y, z, yaw, pitch, roll
    finger_qpos: np.ndarray       # [2] left, right
    slot_qpos: np.ndarray         # [F] start of each slot's free joint (pos, quat)
    slot_dof: np.ndarray          # [F] start of each slot's 6 dofs
    slot_body: np.ndarray         # [F]
    slot_geoms: np.ndarray        # [F, P]
    slot_eq: np.ndarray           # [F] weld ids
    stand_geom: int
    stand_mocap: int
    fixture_body: np.ndarray      # [X] root body of each fixture
    object_mocap: np.ndarray      # [O] mocap index of each static object
    object_body: np.ndarray       # [O]
    art_qpos: np.ndarray          # [A] qpos address of each articulation's joint
    art_body: np.ndarray          # [A] its child body
    art_eq: np.ndarray            # [A] its connect id
    art_names: tuple              # [A] (fixture instance, articulation name)
    burner_geom: np.ndarray       # [B] stove burners (lit per world when their knob is on)
    burner_art: np.ndarray        # [B] articulation index of the knob of each burner
    geom: dict                    # geom name -> id
    body: dict                    # body name -> id
    hand_body: int                # the body holding grasps: the hand, or the Panda's gripper
    robot: object = None          # panda.PandaIndex of a Panda scene (arm_qpos / finger_qpos are then empty)


def scene_index(model: mujoco.MjModel, spec: SceneSpec) -> SceneIndex:
    def nid(kind, name):
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            raise KeyError(f"scene {spec.name}: no {kind} named {name!r}")
        return i

    def jid(name):
        return nid(mujoco.mjtObj.mjOBJ_JOINT, name)

    def bid(name):
        return nid(mujoco.mjtObj.mjOBJ_BODY, name)

    geoms = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(model.ngeom)}
    bodies = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(model.nbody)}
    arts = [(name, a) for name, cat in spec.fixtures for a in fixtures.FIXTURES[cat].articulations]
    burners = [(geoms[f"{name}/2"], arts.index((name, "knob"))) for name, cat in spec.fixtures if cat == "flat_stove"]
    is_panda = spec.robot == "panda"
    hand = () if is_panda else ("ee_x", "ee_y", "ee_z", "ee_yaw", "ee_pitch", "ee_roll")
    hand_fingers = () if is_panda else ("finger_left", "finger_right")
    return SceneIndex(
        arm_qpos=np.array([model.jnt_qposadr[jid(j)] for j in hand], int),
        finger_qpos=np.array([model.jnt_qposadr[jid(j)] for j in hand_fingers], int),
        slot_qpos=np.array([model.jnt_qposadr[jid(f"slot{k}")] for k in range(spec.slots)], int),
        slot_dof=np.array([model.jnt_dofadr[jid(f"slot{k}")] for k in range(spec.slots)], int),
        slot_body=np.array([bid(f"slot{k}") for k in range(spec.slots)], int),
        slot_geoms=np.array([[geoms[f"slot{k}/{p}"] for p in range(spec.slot_parts)] for k in range(spec.slots)],
                            int).reshape(spec.slots, spec.slot_parts),
        slot_eq=np.array([] if is_panda else [nid(mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_slot{k}")
                                              for k in range(spec.slots)], int),
        stand_geom=geoms["stand"], stand_mocap=int(model.body_mocapid[bid("stand")]),
        fixture_body=np.array([bid(n) for n, _ in spec.fixtures], int),
        object_mocap=np.array([model.body_mocapid[bid(n)] for n, _ in spec.objects], int),
        object_body=np.array([bid(n) for n, _ in spec.objects], int),
        art_qpos=np.array([model.jnt_qposadr[jid(art_body(n, a))] for n, a in arts], int),
        art_body=np.array([bid(art_body(n, a)) for n, a in arts], int),
        art_eq=np.array([nid(mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{art_body(n, a)}") for n, a in arts], int),
        art_names=tuple(arts),
        burner_geom=np.array([g for g, _ in burners], int), burner_art=np.array([a for _, a in burners], int),
        geom=geoms, body=bodies, hand_body=bid(grip_body_name(spec)),
        robot=panda.index(model) if is_panda else None,
    )

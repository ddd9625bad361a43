"""MJCF builder for the one tabletop scene that every suite shares (DESIGN §4).

Why one scene: MJX compiles a step function per model *structure*, and a compile costs tens of seconds
on CPU. Every task of every suite therefore uses the same bodies; tasks differ only by per-world
fields (object sizes and colours in `geom_size`/`geom_rgba`, container poses in `mocap_pos`, joint
positions) and by their goals. Only primitives that the MJX JAX backend collides and `mjx.ray` hits
are used: plane, box, sphere.

Contact design (keeps MJX's dense solver small): three collision classes by contype/conaffinity,
  SURFACE (table, plate, container floors, drawer tray, cabinet top, stove, mat): contype 2, conaffinity 0
  OBJECT  (the three free objects):                                            contype 1, conaffinity 3
  VISUAL  (robot, container walls, cabinet carcass, knob, stand):              contype 0, conaffinity 0
so objects touch surfaces and each other and nothing else is ever tested, and MJX's broad phase keeps
only the nearest `max_geom_pairs` pairs of each geom-type group. On CPU `env.get_core` switches the
mass matrix to sparse (`opt.jacobian`), which keeps its factorisation out of LAPACK: two batched LAPACK
Cholesky kernels running concurrently deadlock XLA's small CPU thread pool once the batch is large
(seen at 100 worlds on 2 cores); accelerators keep the dense default.

Grasping (documented simplification): the two fingers are real actuated slide joints, but they do not
collide. A grasp is an MJX equality constraint (`connect`, 3 rows) between the end-effector point and
the object's centre (or the drawer handle / knob lever tip), toggled per world through `eq_active`
by the environment when the gripper closes near a graspable point. The constraint force is solved by
MuJoCo like any other, so the carried object has honest dynamics (inertia, collisions, gravity).

World frame = robot base frame. The end-effector point (between the fingertips) is the hand body's
origin; its pose is (x, y, z, yaw, pitch, roll) = qpos of the joint chain slide x, slide y, slide z,
hinge z, hinge y, hinge x, so R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

SURFACE = dict(contype="2", conaffinity="0")
OBJECT = dict(contype="1", conaffinity="3")
VISUAL = dict(contype="0", conaffinity="0")

TIMESTEP = 0.01          # s; 5 substeps per 20 Hz control step
FINGER_OPEN = 0.04       # m, each finger's slide position when open
HIDDEN_Z = -1.0          # mocap bodies parked below the table take no part in the scene

# Names of the free objects (slot 0 and 1 are boxes, slot 2 a sphere) and of mocap bodies.
OBJECT_SLOTS = ("obj0", "obj1", "obj2")
OBJECT_SHAPES = ("box", "box", "sphere")
MOCAP_BODIES = ("plate", "bowl", "basket", "stand", "mat")

# Fixed furniture (LIBERO-goal-like layout: one cabinet with a drawer, one stove with a knob).
CABINET_POS = (-0.24, -0.19, 0.0)
CABINET_HALF = (0.08, 0.10, 0.08)     # carcass half extents (visual)
DRAWER_RANGE = (0.0, 0.17)            # m along +x (towards the camera)
DRAWER_HANDLE = (0.105, 0.0, 0.07)    # handle grasp point in the drawer body frame
STOVE_POS = (-0.24, 0.20, 0.0)
KNOB_POS = (-0.20, 0.05, 0.0)         # world position of the knob hinge axis
KNOB_RANGE = (0.0, 1.7)               # rad about +z
KNOB_TIP = (0.055, 0.0, 0.035)        # lever tip grasp point in the knob body frame

# Per-world resizable geoms: their `geom_size` rows live in the environment state.
RESIZABLE = OBJECT_SLOTS + ("stand",)


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Default sizes/colours; per-task values override them per world at reset."""
    object_half: tuple = ((0.02, 0.02, 0.02), (0.02, 0.02, 0.02), (0.022, 0.0, 0.0))
    object_rgba: tuple = ((0.8, 0.1, 0.1, 1), (0.1, 0.2, 0.8, 1), (0.1, 0.7, 0.2, 1))
    plate_half: tuple = (0.065, 0.065, 0.005)
    bowl_half: tuple = (0.055, 0.055, 0.03)       # (x, y, wall height / 2)
    basket_half: tuple = (0.075, 0.075, 0.045)
    mat_half: tuple = (0.045, 0.045, 0.01)        # a 2 cm sponge mat (the "support" variation)
    table_rgba: tuple = (0.62, 0.48, 0.33, 1)
    max_geom_pairs: int = 4                        # MJX broad phase: nearest pairs per type group


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _geom(parent, name, gtype, size, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1), cls=VISUAL, **extra):
    attrs = dict(name=name, type=gtype, size=_fmt(size), pos=_fmt(pos), rgba=_fmt(rgba), **cls)
    attrs.update({k: str(v) for k, v in extra.items()})
    return ET.SubElement(parent, "geom", attrs)


def _container(world, name, half, rgba, thickness=0.005):
    """A mocap container: a colliding floor and four visual walls of height 2*half[2] (bowl, basket)."""
    body = ET.SubElement(world, "body", dict(name=name, mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
    hx, hy, hz = half
    _geom(body, f"{name}_floor", "box", (hx, hy, thickness), (0, 0, thickness), rgba, SURFACE)
    wall_rgba = tuple(0.8 * c for c in rgba[:3]) + (1,)
    z = 2 * thickness + hz
    _geom(body, f"{name}_wall_px", "box", (thickness, hy, hz), (hx - thickness, 0, z), wall_rgba)
    _geom(body, f"{name}_wall_nx", "box", (thickness, hy, hz), (-hx + thickness, 0, z), wall_rgba)
    _geom(body, f"{name}_wall_py", "box", (hx, thickness, hz), (0, hy - thickness, z), wall_rgba)
    _geom(body, f"{name}_wall_ny", "box", (hx, thickness, hz), (0, -hy + thickness, z), wall_rgba)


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


def _cabinet(world):
    cab = ET.SubElement(world, "body", dict(name="cabinet", pos=_fmt(CABINET_POS)))
    hx, hy, hz = CABINET_HALF
    wood = (0.55, 0.35, 0.2, 1)
    _geom(cab, "cabinet_carcass", "box", CABINET_HALF, (0, 0, hz), wood)
    _geom(cab, "cabinet_top", "box", (hx, hy, 0.01), (0, 0, 2 * hz + 0.01), wood, SURFACE)
    drawer = ET.SubElement(cab, "body", dict(name="drawer", pos="0 0 0"))
    ET.SubElement(drawer, "inertial", dict(pos="0 0 0.04", mass="0.3", diaginertia="1e-3 1e-3 1e-3"))
    ET.SubElement(drawer, "joint", dict(name="drawer", type="slide", axis="1 0 0",
                                        range=_fmt(DRAWER_RANGE), damping="8"))
    light = (0.7, 0.5, 0.3, 1)
    _geom(drawer, "drawer_tray", "box", (0.07, 0.085, 0.005), (0, 0, 0.03), light, SURFACE)
    _geom(drawer, "drawer_front", "box", (0.005, 0.095, 0.045), (hx + 0.006, 0, 0.07), light)
    _geom(drawer, "drawer_back", "box", (0.004, 0.085, 0.025), (-0.066, 0, 0.06), light)
    _geom(drawer, "drawer_handle", "box", (0.012, 0.03, 0.008), DRAWER_HANDLE, (0.2, 0.2, 0.2, 1))


def _stove(world):
    stove = ET.SubElement(world, "body", dict(name="stove", pos=_fmt(STOVE_POS)))
    _geom(stove, "stove_base", "box", (0.08, 0.08, 0.02), (0, 0, 0.02), (0.3, 0.3, 0.32, 1), SURFACE)
    _geom(stove, "burner", "box", (0.05, 0.05, 0.002), (0, 0, 0.042), (0.1, 0.1, 0.1, 1))
    knob = ET.SubElement(world, "body", dict(name="knob", pos=_fmt(KNOB_POS)))
    ET.SubElement(knob, "inertial", dict(pos="0 0 0.02", mass="0.05", diaginertia="1e-4 1e-4 1e-4"))
    ET.SubElement(knob, "joint", dict(name="knob", type="hinge", axis="0 0 1", range=_fmt(KNOB_RANGE),
                                      damping="0.3"))
    _geom(knob, "knob_hub", "box", (0.015, 0.015, 0.02), (0, 0, 0.02), (0.15, 0.15, 0.15, 1))
    _geom(knob, "knob_lever", "box", (0.03, 0.007, 0.007), (0.03, 0, KNOB_TIP[2]), (0.85, 0.85, 0.85, 1))


def build_mjcf(spec: SceneSpec = SceneSpec()) -> str:
    """The scene as an MJCF string (table, gripper, 3 free objects, containers, drawer, knob)."""
    root = ET.Element("mujoco", dict(model="geovla_tabletop"))
    ET.SubElement(root, "compiler", dict(angle="radian", autolimits="true"))
    ET.SubElement(root, "option", dict(timestep=str(TIMESTEP), iterations="6", ls_iterations="8",
                                       gravity="0 0 -9.81"))
    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", dict(name="max_geom_pairs", data=str(spec.max_geom_pairs)))
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "material", dict(name="table_mat", rgba=_fmt(spec.table_rgba)))  # mjx.ray needs one
    world = ET.SubElement(root, "worldbody")
    _geom(world, "table", "plane", (1.5, 1.5, 0.05), (0, 0, 0), spec.table_rgba, SURFACE)
    _gripper(world)
    for slot, shape, half, rgba in zip(OBJECT_SLOTS, OBJECT_SHAPES, spec.object_half, spec.object_rgba):
        body = ET.SubElement(world, "body", dict(name=slot, pos=_fmt((0.9, 0, 0.05))))
        # Rotational damping: a carried object hangs from its centre and must not keep spinning.
        ET.SubElement(body, "joint", dict(name=slot, type="free", damping="0.002"))
        size = half if shape == "box" else half[:1]
        _geom(body, slot, shape, size, (0, 0, 0), rgba, OBJECT, density="600", friction="1 0.01 0.001")
    plate = ET.SubElement(world, "body", dict(name="plate", mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
    _geom(plate, "plate", "box", spec.plate_half, (0, 0, spec.plate_half[2]), (0.92, 0.92, 0.9, 1), SURFACE)
    _container(world, "bowl", spec.bowl_half, (0.85, 0.75, 0.55, 1))
    _container(world, "basket", spec.basket_half, (0.6, 0.45, 0.25, 1))
    stand = ET.SubElement(world, "body", dict(name="stand", mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
    _geom(stand, "stand", "box", (0.06, 0.06, 0.025), (0, 0, 0), (0.45, 0.45, 0.5, 1))
    mat = ET.SubElement(world, "body", dict(name="mat", mocap="true", pos=_fmt((0, 0, HIDDEN_Z))))
    _geom(mat, "mat", "box", spec.mat_half, (0, 0, spec.mat_half[2]), (0.95, 0.85, 0.2, 1), SURFACE)
    _cabinet(world)
    _stove(world)
    equality = ET.SubElement(root, "equality")
    for target in OBJECT_SLOTS + ("drawer", "knob"):
        ET.SubElement(equality, "connect", dict(name=f"grasp_{target}", body1="hand", body2=target,
                                                anchor="0 0 0", active="false"))
    actuator = ET.SubElement(root, "actuator")
    for joint, kp in (("ee_x", 800), ("ee_y", 800), ("ee_z", 800), ("ee_yaw", 20), ("ee_pitch", 20),
                      ("ee_roll", 20), ("finger_left", 100), ("finger_right", 100)):
        ET.SubElement(actuator, "position", dict(name=joint, joint=joint, kp=str(kp)))
    return ET.tostring(root, encoding="unicode")


# Body-frame grasp points (the connect constraint's anchor on body2).
GRASP_POINTS = {"obj0": (0, 0, 0), "obj1": (0, 0, 0), "obj2": (0, 0, 0),
                "drawer": DRAWER_HANDLE, "knob": KNOB_TIP}


def load_model(spec: SceneSpec = SceneSpec()) -> mujoco.MjModel:
    """Compile the scene and set the grasp constraints' anchors (hand origin <-> grasp point)."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(spec))
    for target, point in GRASP_POINTS.items():
        eq = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{target}")
        model.eq_data[eq, 0:3] = 0.0
        model.eq_data[eq, 3:6] = point
    return model


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Ids and qpos addresses the environment, predicates and expert read (static numpy ints)."""
    arm_qpos: np.ndarray        # [6] x, y, z, yaw, pitch, roll
    finger_qpos: np.ndarray     # [2] left, right
    object_qpos: np.ndarray     # [3] start of each free joint (7 values: pos, quat)
    object_dof: np.ndarray      # [3] start of each free joint's 6 dofs
    drawer_qpos: int
    knob_qpos: int
    object_body: np.ndarray     # [3]
    object_geom: np.ndarray     # [3]
    resizable_geom: np.ndarray  # [4] objects then stand
    mocap_id: dict              # body name -> mocap index
    geom: dict                  # geom name -> id
    body: dict                  # body name -> id
    grasp_eq: np.ndarray        # [5] equality ids: obj0..2, drawer, knob
    hand_body: int


def scene_index(model: mujoco.MjModel) -> SceneIndex:
    def jid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def bid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    geoms = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(model.ngeom)}
    bodies = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(model.nbody)}
    arm = ["ee_x", "ee_y", "ee_z", "ee_yaw", "ee_pitch", "ee_roll"]
    return SceneIndex(
        arm_qpos=np.array([model.jnt_qposadr[jid(j)] for j in arm]),
        finger_qpos=np.array([model.jnt_qposadr[jid(f"finger_{s}")] for s in ("left", "right")]),
        object_qpos=np.array([model.jnt_qposadr[jid(s)] for s in OBJECT_SLOTS]),
        object_dof=np.array([model.jnt_dofadr[jid(s)] for s in OBJECT_SLOTS]),
        drawer_qpos=int(model.jnt_qposadr[jid("drawer")]),
        knob_qpos=int(model.jnt_qposadr[jid("knob")]),
        object_body=np.array([bid(s) for s in OBJECT_SLOTS]),
        object_geom=np.array([geoms[s] for s in OBJECT_SLOTS]),
        resizable_geom=np.array([geoms[s] for s in RESIZABLE]),
        mocap_id={name: int(model.body_mocapid[bid(name)]) for name in MOCAP_BODIES},
        geom=geoms,
        body=bodies,
        grasp_eq=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{t}")
                           for t in OBJECT_SLOTS + ("drawer", "knob")]),
        hand_body=bid("hand"),
    )

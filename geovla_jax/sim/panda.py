"""LIBERO's robot as primitives: a Franka Panda (robosuite's kinematics and dynamics) on a RethinkMount, with
the PandaGripper's two position-controlled fingers (docs/architecture.md §8).

LIBERO runs robosuite 1.4's `MountedPanda`: robosuite's Panda robot.xml (link frames, joint ranges, the link
masses and diagonal inertias robosuite gives them, which are not Franka's CAD values), joint damping
(0.1 on joints 1-5, 0.01 on 6-7), robosuite's default armature 5 / (i + 1) and frictionloss 0.1, torque
motors limited to +-80 N m (joints 1-5) and +-12 N m (6-7); the gripper's fingers slide 0..0.04 m each
(damping 100, armature 1, frictionloss 1) under position actuators with kp 1000 and forces within +-20 N.
Every number below is one of those, or the mount's, read from robosuite's XML and compiled model. The
controlled point is robosuite's `grip_site` (`SITE`): 0.097 m along the hand's axis past the flange
frame, between the finger pads.

What differs from robosuite (on purpose, so MJX stays fast):
  - geometry: robosuite collides through the links' meshes; here every geom is a box, capsule or
    sphere (what our ray caster draws, sim/camera.py), fitted to robosuite's visual meshes (capsules
    around each joint axis, radius = the 99th percentile of the mesh's distance to the axis).
  - contacts, after mujoco_playground's MJX Panda: only the hand box and the two finger pads collide
    (robosuite's pad boxes, friction 2, solref 0.01 0.5); the links and the mount are drawn, not
    collided (`arm_collision=True` lets the links touch surfaces). Classes by contype / conaffinity in
    scene.py's bits: GRIPPER (contype 0, conaffinity 7) touches OBJECT (contype 1), SURFACE (contype 2) and
    GRASPABLE (contype 4: the visual parts of carried objects, so the fingers can close on a bowl's walls)
    geoms but not itself.

Frames: names are prefixed (`prefix`, default "panda/"); `attach` adds the body tree under a worldbody at
`base_pos` with the actuators and contact exclusions under the same <mujoco> root, so scene.py can take the
robot in place of its Cartesian hand. Our world frame is LIBERO's table frame with the table top at z = 0
(scene.py); LIBERO's kitchen table top is at z = 0.90 in its world and the MountedPanda's base (link0) at
(-0.66, 0, 0.912), so `BASE_POS` = (-0.66, 0, 0.012).

    m = panda.load_test_model(box=True)          # robot + table plane + a free cube, for tests and benches
    idx = panda.index(m)                          # qpos / dof / actuator / site addresses
    qpos = panda.initial_qpos(m, idx)             # the arm at LIBERO's init_qpos
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

PREFIX = "panda/"
BASE_POS = (-0.66, 0.0, 0.012)     # link0 in our world frame (LIBERO's kitchen table scenes)
# LIBERO's MountedPanda.init_qpos
INIT_QPOS = np.array([0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.2267522, np.pi / 4])
FINGER_INIT = np.array([0.020833, -0.020833])      # PandaGripper.init_qpos
TORQUE_LIMIT = np.array([80.0, 80.0, 80.0, 80.0, 80.0, 12.0, 12.0])
FINGER_RANGE = ((0.0, 0.04), (-0.04, 0.0))
TIMESTEP = 0.002                   # robosuite's SIMULATION_TIMESTEP; 25 substeps per 20 Hz control step
SITE = "grip_site"

GRIPPER = dict(contype="0", conaffinity="7")   # hits scene.OBJECT (contype 1), SURFACE (2) and GRASPABLE (4)
LINK_SURFACE = dict(contype="0", conaffinity="2")  # links with arm_collision: surfaces only
VISUAL = dict(contype="0", conaffinity="0")
SURFACE = dict(contype="2", conaffinity="0")   # scene.SURFACE (the test model's table)
OBJECT = dict(contype="1", conaffinity="3")    # scene.OBJECT (the test model's cube)

WHITE, DARK, GREY, MOUNT = (0.95, 0.95, 0.95, 1), (0.25, 0.25, 0.25, 1), (0.5, 0.5, 0.5, 1), (0.2, 0.2, 0.2, 1)


@dataclasses.dataclass(frozen=True)
class Link:
    """One arm link: its frame in the parent's, its joint (axis z), its inertial and its primitives."""
    name: str
    pos: tuple
    quat: tuple
    mass: float
    ipos: tuple
    inertia: float                  # robosuite's diagonal inertia, the same on all three axes
    joint: tuple | None = None      # (range lo, hi, damping, armature, frictionloss)
    geoms: tuple = ()               # ("capsule", fromto(6), radius) | ("sphere", pos, radius) | ("box", pos, half)


_Q_MX = (0.707107, -0.707107, 0, 0)    # -90 degrees about x
_Q_PX = (0.707107, 0.707107, 0, 0)     # +90 degrees about x


def _arm_joint(lo, hi, i, damping):
    return (lo, hi, damping, 5.0 / (i + 1), 0.1)


LINKS = (
    Link("link0", (0, 0, 0), (1, 0, 0, 0), 4.0, (0, 0, 0.05), 0.4, None,
         (("box", (-0.041, 0, 0.07), (0.113, 0.095, 0.07)),)),
    Link("link1", (0, 0, 0.333), (1, 0, 0, 0), 3.0, (0, 0, -0.07), 0.3, _arm_joint(-2.8973, 2.8973, 0, 0.1),
         (("capsule", (0, 0, -0.118, 0, 0, -0.019), 0.074), ("sphere", (0, -0.065, 0), 0.074))),
    Link("link2", (0, 0, 0), _Q_MX, 3.0, (0, -0.1, 0), 0.3, _arm_joint(-1.7628, 1.7628, 1, 0.1),
         (("sphere", (0, 0, 0.066), 0.075), ("capsule", (0, -0.019, 0, 0, -0.12, 0), 0.074))),
    Link("link3", (0, -0.316, 0), _Q_PX, 2.0, (0.04, 0, -0.05), 0.2, _arm_joint(-2.8973, 2.8973, 2, 0.1),
         (("capsule", (0, 0, -0.054, 0, 0, -0.019), 0.067), ("sphere", (0.0825, 0.046, 0), 0.069))),
    Link("link4", (0.0825, 0, 0), _Q_PX, 2.0, (-0.04, 0.05, 0), 0.2, _arm_joint(-3.0718, -0.0698, 3, 0.1),
         (("sphere", (0, 0, 0.046), 0.069), ("capsule", (-0.0825, 0.019, 0, -0.0825, 0.057, 0), 0.067))),
    Link("link5", (-0.0825, 0.384, 0), _Q_MX, 2.0, (0, 0, -0.15), 0.2, _arm_joint(-2.8973, 2.8973, 4, 0.1),
         (("capsule", (0, 0, -0.2, 0, 0, -0.056), 0.06), ("capsule", (0, 0.035, -0.1, 0, 0.073, 0), 0.065))),
    Link("link6", (0, 0, 0), _Q_PX, 1.5, (0.06, 0, 0), 0.1, _arm_joint(-0.0175, 3.7525, 5, 0.01),
         (("sphere", (0, 0, 0.019), 0.061), ("capsule", (0.088, 0.0245, 0, 0.088, 0.006, 0), 0.057))),
    Link("link7", (0.088, 0, 0), _Q_PX, 0.5, (0, 0, 0.08), 0.05, _arm_joint(-2.8973, 2.8973, 6, 0.01),
         (("capsule", (0, 0, 0.06, 0, 0, 0.095), 0.055),)),
)
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# The hand's collision box in the gripper body (robosuite's hand mesh bounds; long along the fingers' travel,
# the body's x) and the grip site's offset along the hand's axis: the expert plans around them too.
HAND_BOX_POS, HAND_BOX_HALF = (0.0017, 0.0, 0.02), (0.102, 0.0315, 0.046)
GRIP_SITE_Z = 0.097


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.atleast_1d(values))


def _prim(body, name, kind, where, size, rgba, cls, **extra):
    attrs = dict(name=name, type=kind, rgba=_fmt(rgba), **cls)
    if kind == "capsule":
        attrs.update(fromto=_fmt(where), size=_fmt(size))
    else:
        attrs.update(pos=_fmt(where), size=_fmt(size))
    attrs.update({k: str(v) for k, v in extra.items()})
    return ET.SubElement(body, "geom", attrs)


def _inertial(body, pos, mass, diag, quat=None):
    attrs = dict(pos=_fmt(pos), mass=_fmt(mass), diaginertia=_fmt(diag))
    if quat is not None:
        attrs["quat"] = _fmt(quat)
    ET.SubElement(body, "inertial", attrs)


def _gripper(parent, p, rgba_hand=WHITE):
    """The PandaGripper under the flange body: hand, grip site, two sliding fingers with pad boxes."""
    hand = ET.SubElement(parent, "body", dict(name=f"{p}right_gripper", quat="0.707107 0 0 -0.707107"))
    _inertial(hand, (0, 0, 0.17), 0.3, (0.09, 0.07, 0.05), quat=(0.707107, 0.707107, 0, 0))
    _prim(hand, f"{p}hand", "box", HAND_BOX_POS, HAND_BOX_HALF, rgba_hand, GRIPPER)
    eef = ET.SubElement(hand, "body", dict(name=f"{p}eef", pos=_fmt((0, 0, GRIP_SITE_Z))))
    ET.SubElement(eef, "site", dict(name=f"{p}{SITE}", pos="0 0 0", size="0.01", rgba="1 0 0 0.5", group="1"))
    for k, (side, sign) in enumerate((("left", 1), ("right", -1))):
        lo, hi = FINGER_RANGE[k]
        finger = ET.SubElement(hand, "body", dict(name=f"{p}{side}finger", pos="0 0 0.0524",
                                                  quat="0.707107 0 0 0.707107"))
        _inertial(finger, (0, 0, 0.05), 0.1, (0.01, 0.01, 0.005))
        ET.SubElement(finger, "joint", dict(name=f"{p}{FINGER_JOINTS[k]}", type="slide", axis="0 1 0",
                                            range=_fmt((lo, hi)), damping="100", armature="1", frictionloss="1"))
        # robosuite's finger meshes collide too (condim 4: torsional friction, so a part held by its edge
        # does not swing about the pads); here a box around each finger.
        _prim(finger, f"{p}{side}finger", "box", (0, sign * 0.0132, 0.027), (0.0105, 0.0132, 0.027), GREY, GRIPPER,
              friction="1 0.005 0.0001", condim="4", solref="0.02 1")
        tip = ET.SubElement(finger, "body", dict(name=f"{p}{side}finger_tip", pos=_fmt((0, sign * 0.0085, 0.056))))
        _inertial(tip, (0, 0, 0), 0.01, (0.01, 0.01, 0.01))
        _prim(tip, f"{p}{side}pad", "box", (0, -sign * 0.005, -0.015), (0.008, 0.004, 0.008), DARK, GRIPPER,
              friction="2 0.05 0.0001", solref="0.01 0.5")


def _mount(parent, p):
    """RethinkMount (static, drawn only): its frame sits 0.01 m above link0."""
    mount = ET.SubElement(parent, "body", dict(name=f"{p}mount", pos="0 0 0.01"))
    _prim(mount, f"{p}mount_controller_box", "box", (-0.325, 0, -0.38), (0.11, 0.2, 0.265), MOUNT, VISUAL)
    _prim(mount, f"{p}mount_feet", "box", (-0.1225, 0, -0.758), (0.385, 0.35, 0.155), MOUNT, VISUAL)
    _prim(mount, f"{p}mount_torso", "box", (0, 0, -0.05), (0.05, 0.05, 0.05), MOUNT, VISUAL)
    # the pedestal: robosuite's cylinder (radius 0.18, half height 0.31) as a capsule of the same height
    _prim(mount, f"{p}mount_pedestal", "capsule", (-0.02, 0, -0.6 + 0.18, -0.02, 0, 0.02 - 0.18), 0.18, MOUNT, VISUAL)


def attach(root: ET.Element, world: ET.Element, prefix: str = PREFIX, base_pos=BASE_POS,
           arm_collision: bool = False, mount: bool = True) -> ET.Element:
    """Add the robot to an MJCF tree: its body tree under `world` (a worldbody or any body) at `base_pos`,
    its 9 actuators (7 torque motors, 2 finger position servos) under `root`'s <actuator>, and contact
    exclusions of neighbouring links under `root`'s <contact>. `mount=False` is LIBERO's OnTheGroundPanda
    (living room and floor scenes, sim/arenas.py). Returns the base body."""
    p = prefix
    base = ET.SubElement(world, "body", dict(name=f"{p}base", pos=_fmt(base_pos)))
    parent = base
    link_cls = LINK_SURFACE if arm_collision else VISUAL
    for i, link in enumerate(LINKS):
        body = ET.SubElement(parent, "body", dict(name=f"{p}{link.name}", pos=_fmt(link.pos), quat=_fmt(link.quat)))
        _inertial(body, link.ipos, link.mass, (link.inertia,) * 3)
        if link.joint is not None:
            lo, hi, damping, armature, frictionloss = link.joint
            ET.SubElement(body, "joint", dict(name=f"{p}joint{i}", type="hinge", axis="0 0 1", range=_fmt((lo, hi)),
                                              damping=_fmt(damping), armature=_fmt(armature),
                                              frictionloss=_fmt(frictionloss)))
        for k, (kind, where, size) in enumerate(link.geoms):
            rgba = WHITE if k == 0 else DARK
            _prim(body, f"{p}{link.name}_{k}", kind, where, size, rgba, VISUAL if i == 0 else link_cls)
        parent = body
    flange = ET.SubElement(parent, "body", dict(name=f"{p}right_hand", pos="0 0 0.1065", quat="0.924 0 0 -0.383"))
    _inertial(flange, (0, 0, 0), 0.5, (0.05, 0.05, 0.05))
    _gripper(flange, p)
    if mount:
        _mount(base, p)

    actuator = root.find("actuator")
    if actuator is None:
        actuator = ET.SubElement(root, "actuator")
    for j, limit in zip(ARM_JOINTS, TORQUE_LIMIT):
        ET.SubElement(actuator, "motor", dict(name=f"{p}torq_{j}", joint=f"{p}{j}", ctrlrange=_fmt((-limit, limit))))
    for j, (lo, hi) in zip(FINGER_JOINTS, FINGER_RANGE):
        ET.SubElement(actuator, "position", dict(name=f"{p}{j}", joint=f"{p}{j}", kp="1000", ctrlrange=_fmt((lo, hi)),
                                                 forcerange="-20 20"))
    contact = root.find("contact")
    if contact is None:
        contact = ET.SubElement(root, "contact")
    chain = [f"{p}{link.name}" for link in LINKS] + [f"{p}right_hand", f"{p}right_gripper"]
    for a, b in zip(chain[:-1], chain[1:]):
        ET.SubElement(contact, "exclude", dict(body1=a, body2=b))
    return base


AIR = dict(density="1.2", viscosity="2e-05")    # robosuite's base.xml


# Friction cones: robosuite's base.xml has elliptic ones. MJX's Newton step for elliptic cones assembles a dense
# [rows, rows] matrix contact by contact, and on an H200 a Panda scene's env.step then cost 8x more at 256
# worlds than with pyramidal cones, growing in proportion to the batch (BENCHMARKS.md, "The Panda's step by
# friction cone"). The scripted expert did as well under either (docs/architecture.md §8), so the models use
# pyramidal cones; "elliptic" gives robosuite's.
CONE = "pyramidal"


def option_attrs(timestep: float = TIMESTEP, iterations: int = 10, ls_iterations: int = 8, air: bool = True,
                 cone: str = CONE) -> dict:
    """<option> of the robot's models as robosuite's base.xml sets it but for the cone type (CONE): its
    timestep, Euler with implicit damping, impratio 20, and air (density 1.2, viscosity 2e-5), which is
    not negligible here: MuJoCo's fluid model drags each body as its inertia-equivalent box, and
    robosuite's placeholder inertias (0.01-0.09 kg m^2 on 0.01-0.5 kg bodies) make those boxes 1-2 m wide,
    so the air slows the gripper's rotation by ~12% (docs/architecture.md §8). Fewer solver iterations than
    robosuite's 100 (Newton)."""
    if cone not in ("pyramidal", "elliptic"):
        raise ValueError(f"option_attrs cone must be 'pyramidal' or 'elliptic', got {cone!r}")
    attrs = dict(timestep=_fmt(timestep), integrator="Euler", cone=cone, impratio="20", gravity="0 0 -9.81",
                 iterations=str(iterations), ls_iterations=str(ls_iterations))
    if air:
        attrs.update(AIR)
    return attrs


BOX_HALF = 0.02                   # the test cube: 4 cm, 0.1 kg
BOX_MASS = 0.1


def build_test_mjcf(box: bool = False, box_pos=None, table: bool = True, prefix: str = PREFIX,
                    timestep: float = TIMESTEP, iterations: int = 10, arm_collision: bool = False,
                    air: bool = True) -> str:
    """The robot alone for tests and benches: the table top as a plane at z = 0 (a floor plane at LIBERO's
    floor height, -0.90, without it) and optionally a free 4 cm cube on the table at `box_pos` (x, y)."""
    root = ET.Element("mujoco", dict(model="panda_test"))
    ET.SubElement(root, "compiler", dict(angle="radian", autolimits="true"))
    ET.SubElement(root, "option", option_attrs(timestep, iterations, air=air))
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "material", dict(name="table_mat", rgba="0.62 0.48 0.33 1"))   # mjx.ray needs one
    world = ET.SubElement(root, "worldbody")
    z = 0.0 if table else -0.90
    ET.SubElement(world, "geom", dict(name="table", type="plane", size="3 3 0.05", pos=_fmt((0, 0, z)),
                                      rgba="0.62 0.48 0.33 1", **SURFACE))
    attach(root, world, prefix, arm_collision=arm_collision)
    if box:
        x, y = (-0.2085, 0.0) if box_pos is None else box_pos
        cube = ET.SubElement(world, "body", dict(name="cube", pos=_fmt((x, y, z + BOX_HALF))))
        ET.SubElement(cube, "freejoint", dict(name="cube"))
        h = BOX_HALF
        _inertial(cube, (0, 0, 0), BOX_MASS, (BOX_MASS * (2 * h) ** 2 / 6,) * 3)
        _prim(cube, "cube", "box", (0, 0, 0), (h, h, h), (0.8, 0.2, 0.2, 1), OBJECT, friction="1 0.005 0.0001")
    return ET.tostring(root, encoding="unicode")


def load_test_model(**kwargs) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_test_mjcf(**kwargs))


def initial_qpos(m: mujoco.MjModel, idx: "PandaIndex", arm=INIT_QPOS, fingers=FINGER_INIT) -> np.ndarray:
    """qpos [nq]: the model's qpos0 with the arm at `arm` (LIBERO's initial configuration) and the fingers at
    the gripper's initial opening. (qpos0 itself stays the zero configuration: MuJoCo measures hinge angles
    from it.)"""
    q = m.qpos0.copy()
    q[idx.arm_qpos] = arm
    q[idx.finger_qpos] = fingers
    return q


@dataclasses.dataclass(frozen=True)
class PandaIndex:
    """Addresses of the robot in a compiled model (static numpy ints)."""
    arm_qpos: np.ndarray        # [7]
    arm_dof: np.ndarray         # [7]
    finger_qpos: np.ndarray     # [2]
    finger_dof: np.ndarray      # [2]
    arm_act: np.ndarray         # [7] torque motors
    finger_act: np.ndarray      # [2] finger position servos
    finger_ctrlrange: np.ndarray  # [2, 2]
    torque_limit: np.ndarray    # [7]
    site: int                   # the grip site
    site_body: int
    base_body: int


def index(m: mujoco.MjModel, prefix: str = PREFIX) -> PandaIndex:
    def nid(kind, name):
        i = mujoco.mj_name2id(m, kind, prefix + name)
        if i < 0:
            raise KeyError(f"model {m.names[:20]!r}...: no {kind} named {prefix + name!r}")
        return i
    J, A = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR
    arm = [nid(J, j) for j in ARM_JOINTS]
    fingers = [nid(J, j) for j in FINGER_JOINTS]
    arm_act = np.array([nid(A, f"torq_{j}") for j in ARM_JOINTS])
    finger_act = np.array([nid(A, j) for j in FINGER_JOINTS])
    site = nid(mujoco.mjtObj.mjOBJ_SITE, SITE)
    return PandaIndex(
        arm_qpos=m.jnt_qposadr[arm].copy(), arm_dof=m.jnt_dofadr[arm].copy(),
        finger_qpos=m.jnt_qposadr[fingers].copy(), finger_dof=m.jnt_dofadr[fingers].copy(),
        arm_act=arm_act, finger_act=finger_act, finger_ctrlrange=m.actuator_ctrlrange[finger_act].copy(),
        torque_limit=m.actuator_ctrlrange[arm_act, 1].copy(), site=site, site_body=int(m.site_bodyid[site]),
        base_body=nid(mujoco.mjtObj.mjOBJ_BODY, "base"))

"""Scripted expert: waypoints turned into delta end-effector actions, generic over LIBERO's goal rows.

Each goal row (in `layout.expert_order`) is one stage; a stage runs ten phases whose waypoints are read
from the simulator state every step (so it reacts to where things really are):
  0 above the grasp point at travel height, gripper open     5 down to the pre-place point
  1 down to the grasp point                                   6 into the place point
  2 close and wait                                            7 open and wait
  3 lift (pick-and-place) / pull, push or turn (articulation) 8 back to the pre-place point
  4 carry above the pre-place point, turning the object       9 up to travel height -> next stage
    to the destination's orientation
The pre-place point is 4 cm above the place point, or in front of the fixture for regions reached
from the front (inside the microwave, under a shelf board); phases 4-6 are skipped for articulations.
Grasp points: a slot object's (its category's), a drawer or door handle, the knob's lever tip. Travel
height clears the tallest static thing in the scene with the carried object. A grasp that did not
take (or an object lost on the way) sends the stage back to phase 0; a stage whose row already holds
is skipped, and after the last stage a row that does not hold is done again. With the Panda, a low
solid whose pinch leaves the hand box no room beside a tall neighbour is first pushed clear by the closed
fingers while phase 0 holds (ExpertState.nudge, _nudge_plan); into a region under a board (a shelf's,
the microwave's top) it rolls its hand SHELF_TILT about the fingers' travel, the wrist out of the front,
from the carry until it backs out (upright, the hand is taller than the opening). Diversity comes from
per-episode noise (travel height, grasp offset, orientation wobble) and Gaussian action noise, all
drawn from the expert's rng.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from geovla_jax.shared import compiling
from geovla_jax.sim import action_frames, layout, panda, per_scene, predicates
from geovla_jax.sim.env import ACTION_SCALE, Core, EnvState

WAIT = 3                   # control steps to hold while the gripper closes / opens
TOL_COARSE, TOL_FINE = 0.012, 0.006
HOVER = 0.04               # m above the place point before the last descent
FRONT_CLEAR = 0.28         # m from the place point along the fixture's front, for front-reached regions
DROP = 0.008               # m: objects are released this far above their surface
CLEAR = 0.04               # m between a carried object's bottom and the tallest static thing
OPEN_MARGIN = 0.03         # joint units past the open threshold the expert aims for (m or rad)
TURN_STEP = 0.35           # rad a hinge waypoint leads the handle by (at most 6 cm of arc)
N_PHASES = 10
RETRY_AFTER = 8            # idle steps after the last stage before a row that does not hold is redone


@flax.struct.dataclass
class ExpertState:
    stage: jax.Array       # [N] index of the current goal row
    phase: jax.Array       # [N] 0..9
    counter: jax.Array     # [N] steps spent waiting in phases 2 / 7
    travel_z: jax.Array    # [N] base travel height
    offset: jax.Array      # [N, 3] grasp-point offset (noise)
    rot_bias: jax.Array    # [N, 3] roll/pitch/yaw wobble (noise)
    release: jax.Array     # [N, 3] where the grip site let the object go (the Panda opens and backs off from there)
    key: jax.Array         # [N, 2] per-world rng
    nudge: jax.Array       # [N] the Panda's push of a solid clear of a neighbour (0 none, 1 above, 2 down, 3 push,
                           # 4 up)
    nudged: jax.Array      # [N] bool: this stage's object was pushed once (it is not pushed again)
    nudge_from: jax.Array  # [N, 3] where the push's closed fingers come down beside the object
    nudge_to: jax.Array    # [N, 3] where the grip site ends the push
    nudge_yaw: jax.Array   # [N] the push's yaw of the fingers' travel (across the push)


def init(rng, n: int, noise: float = 1.0) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    return ExpertState(
        stage=jnp.zeros(n, jnp.int32), phase=jnp.zeros(n, jnp.int32), counter=jnp.zeros(n, jnp.int32),
        travel_z=0.22 + noise * jax.random.uniform(k1, (n,), maxval=0.03),
        offset=noise * jax.random.uniform(k2, (n, 3), minval=-0.003, maxval=0.003) * jnp.array([1, 1, 0.5]),
        rot_bias=noise * jax.random.uniform(k3, (n, 3), minval=-0.08, maxval=0.08),
        release=jnp.zeros((n, 3)),
        key=jax.random.split(k4, n),
        nudge=jnp.zeros(n, jnp.int32), nudged=jnp.zeros(n, bool),
        nudge_from=jnp.zeros((n, 3)), nudge_to=jnp.zeros((n, 3)), nudge_yaw=jnp.zeros(n))


def _yaw(xmat):
    return jnp.arctan2(xmat[1, 0], xmat[0, 0])


def _wrap(angle, period):
    return (angle + period / 2) % period - period / 2


def _rotate(v, axis, angle):
    """Rodrigues: v rotated by `angle` about the unit `axis`."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return v * c + jnp.cross(axis, v) * s + axis * jnp.dot(axis, v) * (1 - c)


# With the Panda (env robot="panda"): OSC_POSE moves the grip site ~1.2 cm per step under a full action
# (the hand: ~5 cm), so position errors are amplified (the goal leads the site; the controller's own
# damping keeps it from overshooting), the gripper's ramp takes 8 steps to close, and "pointing down" is
# roll = pi in our Euler angles (the site's z axis points down at LIBERO's init_qpos).
PANDA_GAIN = 2.5
DESCENT_XY_TOL = 0.005      # m: the Panda's last DESCENT_HOLD of a grasp descent waits for its xy error to fall
DESCENT_HOLD = 0.06         # below this (the site lagged 14 mm inward of a bowl's wall as it came down near the
                            # arm's inner reach, and the inner finger landed on the far wall), for at most
DESCENT_HOLD_STEPS = 15     # control steps (where the xy error cannot close, it comes down as before)
PLACE_PATIENCE = 20         # control steps the Panda's descent to a place point may stall within PLACE_NEAR of it
PLACE_NEAR = 0.02           # m before it lets go there (the wine bottle stood on the cabinet's top, the arm at full
                            # stretch 7 mm short of the place point, and the fingers never opened)
PANDA_WAIT = 10
PANDA_ROLL = np.pi
HANDLE_STANDOFF = 0.022    # m in front of a handle where the Panda's grip site closes (pads clear the face)
HANDLE_BACKOFF = 0.05     # m the Panda backs off a fixture's face after letting go of its handle
HANDLE_SLIDE = 5           # grasp points spread along a handle bar (its handle_span)
ELBOW_STRAIGHT = -0.25     # rad: joint 4 above this (its limit -0.07) is the arm near full stretch
UNLOCK_RISE = 0.15         # m above the travel height a stretched arm may rise to bend its elbow
DOOR_RADIUS = 0.1          # m: a hinge whose handle is farther than this from its axis is a door (the knob's: 0.038)
DOOR_SETTLE = 0.06         # rad past its open threshold the Panda opens a door before letting go
PUSH_AT = 0.5              # of a door's handle radius from its hinge: where the Panda pushes it shut (its face)
PUSH_DROP = 0.06           # m below the handle's height the Panda's grip site pushes (the hand box under the top)
SHELF_TILT = 1.3           # rad the Panda's hand rolls (the wrist out of the front) into a region under a board
SHELF_IN = 0.03            # m inside that region's front bound the rolled hand sets the object's origin
TILT_MAX = 0.3             # rad the Panda's hand leans (about its fingers' travel, so the pads stay square to
TILT_REACH = 0.36          # what they pinch) with its grip site this near the base (m, horizontal) ...
TILT_RAMP = 0.04           # ... rising from 0 over this much nearer: the wrist stands out from the shoulder.
                           # Upright there, joint 4 sat at its folded limit, a descent stalled (the salad dressing,
                           # 0.24 m out) or the arm drifted along its self-motion into joints 5 and 6's limits
                           # (the red mug, 0.31 m out)
RIM_LEAN = TILT_MAX        # rad a walled object's pinch leans there, about the horizontal tangent (see below)
HAND_CLEARANCE = 0.025     # m: an object may reach this far above the Panda's grip site before it meets the
                           # hand box (0.031 m above the site), so tall objects are grasped near their top


HAND_HALF = panda.HAND_BOX_HALF[:2]   # m: the Panda hand box's half extents along / across the fingers' travel
PUSH_STANDOFF = HAND_HALF[1] + 0.025   # m off a door's face the Panda's site comes down to push it
HAND_FLOOR = panda.GRIP_SITE_Z - panda.HAND_BOX_POS[2] - panda.HAND_BOX_HALF[2]   # m from the grip site up to
                                                                                 # the hand box's bottom (0.031)
FINGER_SPAN = (0.04, 0.066)  # m from the grip site along the travel: the open fingers' inner and outer faces
FINGER_HALF = 0.0105        # m: a finger's half width across the travel
FINGER_DEPTH = 0.0094       # m the fingertips reach below the grip site
PAD_SPAN = (-0.0044, 0.0116)  # m: the finger pads' extent in height about the grip site (panda.py's pad boxes)
RIM_CLEAR = 0.03            # m of clearance around the hand that counts as free
HAND_ROOM_WEIGHT = 3.0      # cm of distance from the base a cm of the hand box's own room is worth (rim_choice)
RIM_SLIDE = 5               # grasp points per wall, spread along it
RIM_HIT_COST = 1.0          # m of score a pinch loses where the open fingers land on something (room 0)
RIM_END = 0.026             # m the outermost point keeps from the wall's end (mid-plane of the wall across):
                            # the finger's half width, that wall's half thickness and the descent's tolerance
                            # (a fingertip landed on the top of the wall across and the descent stalled there)
WALLS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])   # +x, -x, +y, -y (objects.rim_walls)
REACH_MIN = 0.33            # m from the base (horizontal) a rim pinch keeps if it can: nearer than ~0.27 m, at
                            # 0.04-0.15 m over the table, joint 4 is at its limit (fully folded; osc in free space)
                            # and a descent stalls; with 0.29 m, 2 of 8 carries still stalled with joints 5 and 6
                            # at their limits (the black bowl on the stove, libero_spatial 7)


WAY_MARGIN = 0.12          # m: things this near the straight way from the site to its next stop set the travel height


def _entities(core: Core, data, task):
    """The things [E] the Panda's travel and grasps keep clear of: the scene's fixtures, its objects (slot bodies
    for the moved ones), then the articulations' moving parts (their colliding boxes: an open drawer reaches out
    of its cabinet's footprint, and a finger landed on one beside a bowl). Their bodies [E], positions [E, 3]
    (bottom centres), rotations [E, 3, 3], half footprints [E, 2], heights [E] and whether each is present in
    this task [E]."""
    idx, arts = core.index, core.arts
    bodies = jnp.concatenate([jnp.asarray(idx.fixture_body, jnp.int32).reshape(-1),
                              jnp.stack([predicates.object_body(idx, task, o) for o in range(task.obj_slot.shape[0])])])
    parts = jnp.asarray(arts.body)
    part_mat = data.xmat[parts]
    part_pos = data.xpos[parts] + jnp.einsum("aij,aj->ai", part_mat, jnp.asarray(arts.part_centre))
    return (jnp.concatenate([bodies, parts]),
            jnp.concatenate([data.xpos[bodies], part_pos]), jnp.concatenate([data.xmat[bodies], part_mat]),
            jnp.concatenate([task.ent_half, jnp.asarray(arts.part_half)]),
            jnp.concatenate([task.ent_height, jnp.asarray(arts.part_top)]),
            jnp.concatenate([task.ent_kind != layout.PLACE_ABSENT, jnp.asarray(arts.part_collides)]))


def _way_top(core: Core, data, task, start, end, skip):
    """Highest top of the present things within WAY_MARGIN of the straight xy way from `start` to `end` (slot
    `skip` not counted: the object in the hand; -1: none)."""
    _, pos, mat, half, height, there = _entities(core, data, task)
    X = len(core.spec.fixtures)
    there = there & ((skip < 0) | (jnp.arange(pos.shape[0]) != X + task.slot_obj[jnp.maximum(skip, 0)]))
    samples = start[None, :2] + jnp.linspace(0.0, 1.0, 9)[:, None] * (end[:2] - start[:2])[None]       # [9, 2]
    local = jnp.einsum("sei,eij->sej", samples[:, None] - pos[None, :, :2], mat[:, :2, :2])
    gap = jnp.min(jnp.linalg.norm(jnp.maximum(jnp.abs(local) - half[None], 0.0), axis=-1), axis=0)
    return jnp.max(jnp.where(there & (gap < WAY_MARGIN), pos[:, 2] + height, 0.0))


def room(pos, mat, half, counted, points, normals, along, across):
    """[C] xy clearance of points [C, 3] swept `along` their normals [C, 3] and `across` them (offset grids, m)
    from the things [E] (positions [E, 3], rotations [E, 3, 3], half footprints [E, 2]) that `counted` marks."""
    tangents = jnp.stack([-normals[:, 1], normals[:, 0]], -1)
    samples = (points[:, None, None, :2] + along[None, :, None, None] * normals[:, None, None, :2]
               + across[None, None, :, None] * tangents[:, None, None])
    samples = samples.reshape(points.shape[0], -1, 2)
    local = jnp.einsum("wsei,eij->wsej", samples[:, :, None] - pos[None, None, :, :2], mat[:, :2, :2])
    gap = jnp.linalg.norm(jnp.maximum(jnp.abs(local) - half[None, None], 0.0), axis=-1)
    return jnp.min(jnp.where(counted[None, None], gap, jnp.inf), axis=(1, 2))


HAND_ALONG = np.linspace(-HAND_HALF[0], HAND_HALF[0], 7)       # sample offsets of the hand box's footprint
HAND_ACROSS = np.array([-HAND_HALF[1], HAND_HALF[1]])
OPEN_FINGERS_ALONG = np.array([-FINGER_SPAN[1], -FINGER_SPAN[0], FINGER_SPAN[0], FINGER_SPAN[1]])
OPEN_FINGERS_ACROSS = np.array([-FINGER_HALF, FINGER_HALF])


def _grasp_rooms(core: Core, data, task, k, points, normals, site_z, skip_body=-1):
    """([C] clearance of the Panda's hand box, [C] that and the open fingers' together): the hand box long along
    the fingers' travel (`normals` [C, 3]), its grip site at `points` [C, 3] and height `site_z`, from the things
    that reach above its bottom, the open fingers from those that reach above their tips; slot `k` (the object
    taken or held; None: none) and the body `skip_body` (a destination, a drawer taken by its handle) not
    counted."""
    X = len(core.spec.fixtures)
    bodies, pos, mat, half, height, there = _entities(core, data, task)
    there = there & (bodies != skip_body)
    if k is not None:
        there = there & (jnp.arange(pos.shape[0]) != X + task.slot_obj[k])
    top = pos[:, 2] + height
    hand = room(pos, mat, half, there & (top > site_z + HAND_FLOOR - 0.01), points, normals, HAND_ALONG, HAND_ACROSS)
    fingers = room(pos, mat, half, there & (top > site_z - FINGER_DEPTH), points, normals,
                   OPEN_FINGERS_ALONG, OPEN_FINGERS_ACROSS)
    return hand, jnp.minimum(hand, fingers)


def _grasp_room(core: Core, data, task, k, points, normals, site_z, fingers: bool = True, skip_body=-1):
    """[C] clearance of the hand box and (`fingers`) the open fingers (_grasp_rooms; under jit the part not
    returned is not computed)."""
    hand, both = _grasp_rooms(core, data, task, k, points, normals, site_z, skip_body)
    return both if fingers else hand


def rim_candidates(rim):
    """The Panda's candidate pinch points on a walled object with wall mid-planes `rim` = (x, y): [4, RIM_SLIDE, 3]
    in its body frame (z = 0; the grasp height is added), RIM_SLIDE along each of WALLS, and the walls' normals
    [4, 3] (the fingers close along them)."""
    rim = jnp.asarray(rim)
    depth = jnp.stack([rim[0], rim[0], rim[1], rim[1]])                    # wall mid-planes from the centre
    length = jnp.stack([rim[1], rim[1], rim[0], rim[0]])                   # half lengths of the walls
    slide = jnp.linspace(-1.0, 1.0, RIM_SLIDE)[None] * jnp.maximum(length - RIM_END, 0.0)[:, None]    # [4, S]
    normal = jnp.asarray(WALLS, rim.dtype)
    tangent = jnp.stack([-normal[:, 1], normal[:, 0], normal[:, 2]], -1)
    return depth[:, None, None] * normal[:, None] + slide[..., None] * tangent[:, None], normal


def _rim_grasp(core: Core, data, task, k, obj_pos, obj_mat, site_z):
    """Where the Panda pinches a walled object: a point on one of its walls (of those its model allows), with
    the fingers closing along that wall's normal. Candidates are RIM_SLIDE points along each wall; the one taken
    is the nearest the base, but no nearer than REACH_MIN, among those with RIM_CLEAR of room (the hand box, long
    along the fingers' travel, from things that reach above its bottom; the open fingers, both sides of the wall,
    from things that reach above their tips), failing that the one with the most room (rim_choice). Sliding
    along the wall lets the hand box pass beside a tall neighbour (a wine bottle by a bowl) instead of giving
    that wall up. Returns (point [3], normal [3])."""
    local_pts, local_n = rim_candidates(task.slot_rim[k])
    points = (obj_pos + local_pts @ obj_mat.T).reshape(-1, 3)                                       # [C, 3]
    normals = jnp.repeat(jnp.asarray(local_n) @ obj_mat.T, RIM_SLIDE, axis=0)                       # [C, 3]
    hand_clear, clear = _grasp_rooms(core, data, task, k, points, normals, site_z)
    base = jnp.linalg.norm(points[:, :2] - jnp.asarray(core.spec.base_pos[:2]), axis=-1)
    c = rim_choice(clear, hand_clear, base, jnp.repeat(task.slot_rim_walls[k], RIM_SLIDE))
    return points[c], normals[c]


def rim_choice(clear, hand_clear, base, allowed):
    """Index of the rim pinch taken, from each candidate's room `clear` [C] (hand box and open fingers), the hand
    box's alone `hand_clear` [C] (>= clear), its horizontal distance from the robot's base `base` [C] and whether
    its wall is allowed [C]. A weighted score: each cm of room (up to RIM_CLEAR) is worth 10 cm of distance, each
    cm of the hand box's own room HAND_ROOM_WEIGHT cm (it tells apart pinches whose fingers all have little: a
    bowl between a wine bottle, a plate and the cream cheese, where the one nearest the base put the hand box
    against the bottle; the bowl between the bottle and the open top drawer, where it rested on the drawer),
    and each cm nearer the base than REACH_MIN costs as much as a cm of room. A pinch whose open fingers have no
    room at all loses to any that has some, however little (the hand box's room had taken the bowl's wall whose
    outer finger came down on the cream cheese, over one with 4 mm, and the descent stopped on the cheese)."""
    reach = base + 10 * jnp.maximum(REACH_MIN - base, 0.0)
    score = 10 * jnp.minimum(clear, RIM_CLEAR) + HAND_ROOM_WEIGHT * jnp.minimum(hand_clear, RIM_CLEAR) - reach
    score = score - RIM_HIT_COST * (clear <= 0)
    return jnp.argmax(jnp.where(allowed, score, -jnp.inf))


NUDGE_BELOW = 0.003          # m: a solid whose best pinch leaves the hand box less room than this is pushed first
NUDGE_ROOM = 0.012           # m of room (hand box and open fingers) the pinch must have after the push
NUDGE_STEPS = np.array([0.02, 0.03, 0.04, 0.05, 0.06])   # m the push may move the object, the least that works
NUDGE_SHIFTS = np.array([0.0, 0.015, -0.015, 0.03, -0.03, 0.045, -0.045])   # m the push may come off the face's
                             # centre (the hand box, long across the push, kept off the caddy beside the book), the
NUDGE_OVERHANG = 0.012       # closed fingers (+-0.026 m across the push) reaching at most this past the face's end
NUDGE_GAP = 0.008            # m between the closed fingers and the object's face where the push comes down
NUDGE_PUSHER_ROOM = 0.002    # m the pushing hand box (long across the push) keeps from everything else
NUDGE_TOP_CLEAR = 0.01       # m the pushing hand box's bottom keeps above the object's top
NUDGE_LEAN = 0.3             # rad the pushing hand leans over the object (about the fingers' travel), which takes
NUDGE_LEAN_ROOM = 0.009      # m the hand box's bottom edge back from the neighbour behind it (the mug 11 cm off)
NUDGE_PATIENCE = 40          # control steps the push's last 6 cm down, and the push, may take before the pinch
                             # is tried from where the object got to
NUDGE_XY_TOL = 0.004         # m: the push's descent waits over its start for the xy error to fall below this

SLIDE_KEEP = 0.008           # m a slid grasp's finger pads keep from the object's end
SLANTS = np.array([0.0, -0.3, 0.3, -0.6, 0.6])   # rad the fingers' travel may turn off an oblong's narrow axis
MAX_PINCH = 0.072            # m: the widest chord the open fingers (0.08 m) take, with room to spare


def slide_candidates(half):
    """The Panda's candidate pinches of an oblong solid with footprint half extents `half` (long along x):
    offsets [C] of the grip site along its length, slants [C] of the fingers' travel off its y, and whether
    each is allowed [C] (a slanted pinch's chord at most MAX_PINCH; square-on ones always). A slanted
    pinch's pads meet the long faces half[1] * tan(slant) either side of the offset; both keep FINGER_HALF +
    SLIDE_KEEP inside the ends."""
    half = jnp.asarray(half, jnp.float32)
    slant = jnp.asarray(SLANTS, jnp.float32)
    lean = half[1] * jnp.abs(jnp.tan(slant))
    spare = half[0] - FINGER_HALF - SLIDE_KEEP - lean                                          # [A]
    offsets = (jnp.linspace(-1.0, 1.0, RIM_SLIDE)[:, None] * jnp.maximum(spare, 0.0)[None]).reshape(-1)
    ok = jnp.tile((slant == 0) | ((2 * half[1] / jnp.cos(slant) <= MAX_PINCH) & (spare >= 0)), RIM_SLIDE)
    return offsets, jnp.tile(slant, RIM_SLIDE), ok


def _slide_grasp(core: Core, data, task, k, grasp, length, half, ee_yaw):
    """How the Panda pinches a solid across the side perpendicular to `length` [3] (the footprint's long axis
    for an oblong; either axis for a square), half extents `half` (along `length`, across): the centre `grasp`
    square-on, or, if that leaves the hand box or the open fingers less than RIM_CLEAR of room, a point slid
    along `length` (the pads SLIDE_KEEP inside the ends) with the fingers' travel slanted by one of SLANTS (the
    object turns square to the pads as they close). The most room wins, then the least slide, slant and turn
    from the site's yaw `ee_yaw` (the hand box met a milk carton beside the cream cheese; beside the butter a
    slide was not enough). Returns (point [3], the fingers' travel yaw, its score)."""
    offsets, slants, ok = slide_candidates(half)
    points = grasp[None] + offsets[:, None] * length[None]
    yaw = jnp.arctan2(length[1], length[0]) + np.pi / 2 + slants                               # the fingers' travel
    normals = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)], -1)
    clear = _grasp_room(core, data, task, k, points, normals, grasp[2])
    score = (10 * jnp.minimum(clear, RIM_CLEAR) - jnp.abs(offsets) - 0.03 * jnp.abs(slants)
             - 0.01 * jnp.abs(_wrap(yaw - ee_yaw, np.pi)))
    score = jnp.where(ok, score, -jnp.inf)
    c = jnp.argmax(score)
    return points[c], yaw[c], score[c]


def _nudge_plan(core: Core, data, task, k, grasp, pinch_yaw, obj_pos, obj_mat, half, top, nudge_z):
    """Whether and how the Panda pushes solid `k` before pinching it: the hand box, long along the fingers'
    travel, meets a tall neighbour in line with the pinch (the book beside the porcelain mug: it rested on the
    mug's rim, 3.5 cm above the book), and no slide or slant of the pinch escapes it. The push moves the object
    along the pinch's travel (yaw `pinch_yaw`), by the least of NUDGE_STEPS after which the pinch at the moved
    grasp point has NUDGE_ROOM, with the closed fingers coming down NUDGE_GAP off its face at height `nudge_z`,
    at most NUDGE_SHIFTS off the face's centre, and the hand box (turned across the push) clear of the rest at
    both ends of the push. Only a low object is pushed: the hand box, over it, clears its top (`top`, above its
    origin `obj_pos`), and the push stays below its half extent along the push (with friction about 1, a push
    higher than that tips it over instead of sliding it). Returns (whether to push, the pusher's start [3], its
    end [3], its yaw)."""
    n = jnp.stack([jnp.cos(pinch_yaw), jnp.sin(pinch_yaw), 0.0])
    t = jnp.stack([-n[1], n[0], 0.0])
    hand_room, _ = _grasp_rooms(core, data, task, k, grasp[None], n[None], grasp[2])
    extent = jnp.abs(n @ obj_mat[:, 0]) * half[0] + jnp.abs(n @ obj_mat[:, 1]) * half[1]   # along the push
    face = jnp.abs(t @ obj_mat[:, 0]) * half[0] + jnp.abs(t @ obj_mat[:, 1]) * half[1]     # the face's half length
    S, F = len(NUDGE_STEPS), len(NUDGE_SHIFTS)
    sign = jnp.repeat(jnp.array([1.0, -1.0]), S * F)
    step = jnp.tile(jnp.repeat(jnp.asarray(NUDGE_STEPS, jnp.float32), F), 2)
    shift = jnp.tile(jnp.asarray(NUDGE_SHIFTS, jnp.float32), 2 * S)
    way = sign[:, None] * n[None]                                                             # [C, 3]
    pinch_at = grasp[None] + step[:, None] * way
    pinch_room = _grasp_room(core, data, task, k, pinch_at, jnp.broadcast_to(n, pinch_at.shape), grasp[2])
    start = grasp[None] - (extent + FINGER_HALF + NUDGE_GAP) * way + shift[:, None] * t[None]
    start = start.at[:, 2].set(nudge_z)
    end = start + (step + NUDGE_GAP)[:, None] * way
    across = jnp.broadcast_to(t, start.shape)
    lean = NUDGE_LEAN_ROOM * way                      # the leaning hand box stands that much nearer the object
    room_start = _grasp_room(core, data, task, k, start + lean, across, nudge_z, False)
    room_end = _grasp_room(core, data, task, k, end + lean, across, nudge_z, False)
    ok = ((pinch_room >= NUDGE_ROOM) & (room_start > NUDGE_PUSHER_ROOM) & (room_end > NUDGE_PUSHER_ROOM)
          & (jnp.abs(shift) <= face + NUDGE_OVERHANG))
    c = jnp.argmin(jnp.where(ok, step + 0.5 * jnp.abs(shift), jnp.inf))
    height = nudge_z - obj_pos[2]
    low = (top < height + HAND_FLOOR - NUDGE_TOP_CLEAR) & (height < extent)
    return (hand_room[0] < NUDGE_BELOW) & low & ok.any(), start[c], end[c], pinch_yaw + np.pi / 2


def _handle_reach(core: Core, data, task, body, handle, face_out, span, travel_left):
    """Where the Panda's grip site takes a handle: HANDLE_STANDOFF in front of it (along `face_out` [3], out of
    the fixture's or the door's front), at one of HANDLE_SLIDE points along its bar (the moving `body`'s x,
    +-`span`). The one taken gives the hand box, long along the bar, the most room summed over the way the handle
    still has to go (`travel_left` [3]), the centre on a tie: its end rested on a wine bottle beside the bottom
    drawer's handle, 7 mm above it, and the grasp never closed; taken at the centre, it met the bottle halfway
    in. Room is counted up to RIM_CLEAR at each point (at a closed drawer's end the cabinet leaves every point
    little)."""
    reach = handle + HANDLE_STANDOFF * face_out
    bar = data.xmat[body][:, 0]
    slide = jnp.linspace(-1.0, 1.0, HANDLE_SLIDE) * span
    reaches = reach + slide[:, None] * bar                                                          # [S, 3]
    sweep = (reaches[None] + jnp.linspace(0.0, 1.0, 3)[:, None, None] * travel_left).reshape(-1, 3)
    rooms = _grasp_room(core, data, task, None, sweep, jnp.broadcast_to(bar, sweep.shape), handle[2], False,
                        skip_body=body)
    score = jnp.minimum(rooms, RIM_CLEAR).reshape(3, HANDLE_SLIDE).sum(0) - 0.1 * jnp.abs(slide)
    return reaches[jnp.argmax(score)]


TURN_IN_PLACE = 0.3        # rad: a carried object's alignment turn larger than this is made before moving on
WRIST_SOFT_LIMIT = 2.3      # rad: joint 7 (range +-2.897) is kept inside this when a turn has a choice


def _turn(delta, period, q7):
    """A yaw turn equivalent to `delta` modulo `period`: the smallest that leaves the Panda's last joint inside
    WRIST_SOFT_LIMIT (pointing down, a turn of the grip site by +d about the world z moves joint 7 by about -d),
    so a grasp or a carried object's alignment never drives the wrist into its stop. q7=None: the smallest."""
    delta = _wrap(delta, period)
    if q7 is None:
        return delta
    options = jnp.stack([delta, delta - period, delta + period])
    cost = jnp.abs(options) + 10.0 * jnp.maximum(jnp.abs(q7 - options) - WRIST_SOFT_LIMIT, 0.0)
    return options[jnp.argmin(cost)]


def _square_turn(delta, q7, carry, dest, base, room_at=None):
    """The turn that aligns a square footprint held by the Panda (a bowl, a plate): any of `delta`'s quarter-turn
    equivalents looks the same, and a walled object held by its wall turns about the grip site, so the one chosen
    leaves the grip site nearest the base when the object stands at `dest` (a far wall grasp placed far off is
    out of the arm's reach), with joint 7 inside WRIST_SOFT_LIMIT and, other things equal, the shorter turn.
    `room_at(site_xy [5, 2], turns [5])` -> [5], if given, is the hand box's room there, turned so: each cm short
    of RIM_CLEAR costs 10 cm (a bowl put into the top drawer with the hand box long toward the cabinet met its
    top board, which overhangs the drawer)."""
    options = _wrap(delta, np.pi / 2) + np.pi / 2 * jnp.arange(-2, 3)
    c, s = jnp.cos(options), jnp.sin(options)
    site_xy = dest[:2] + jnp.stack([c * carry[0] - s * carry[1], s * carry[0] + c * carry[1]], -1)
    cost = (jnp.linalg.norm(site_xy - base[:2], axis=-1) + 0.02 * jnp.abs(options)
            + 10.0 * jnp.maximum(jnp.abs(q7 - options) - WRIST_SOFT_LIMIT, 0.0))
    if room_at is not None:
        cost = cost + 10.0 * jnp.maximum(RIM_CLEAR - room_at(site_xy, options), 0.0)
    return options[jnp.argmin(cost)]


def lean_about(axis, angle, ee_rot):
    """(roll, pitch) increments of the site's xyz Euler angles that turn a down-pointing hand by `angle` about the
    horizontal world `axis`, whatever its yaw (to first order): the axis split between the site's x, which roll
    turns about, and its y, opposite to pitch's axis there. A lean about the fingers' travel alone does nothing
    when the travel lies across the lean."""
    return angle * jnp.dot(axis, ee_rot[:, 0]), -angle * jnp.dot(axis, ee_rot[:, 1])


def _world_action(core: Core, data, task, es, noise_scale):
    idx, arts = core.index, core.arts
    q = data.qpos
    is_panda = core.is_panda
    if is_panda:
        ee, ee_rot = core.grip_site(data)
        ee_rpy = action_frames.euler_xyz(ee_rot)
    else:
        ee = q[idx.arm_qpos[:3]]
        ee_rpy = jnp.stack([q[idx.arm_qpos[5]], q[idx.arm_qpos[4]], q[idx.arm_qpos[3]]])
    wait = PANDA_WAIT if is_panda else WAIT
    stage_in = es.stage
    n_goals = jnp.sum(task.goal_kind != layout.GOAL_NONE)
    # Closed loop over the rows: a stage whose row already holds is skipped when it starts, and once every
    # stage ran, a row that does not hold (a knob turned back, an object that fell) is done again.
    holds = jnp.stack([predicates.goal_holds(g, task, data, idx, arts) for g in range(task.goal_kind.shape[0])])
    holds = holds | (task.goal_kind == layout.GOAL_NONE)
    skip = (es.phase == 0) & (es.stage < n_goals) & holds[jnp.minimum(es.stage, holds.shape[0] - 1)]
    retry = (es.stage >= n_goals) & ~holds.all() & (es.counter >= RETRY_AFTER)
    es = es.replace(stage=jnp.where(retry, jnp.argmin(holds), es.stage + skip),
                    counter=jnp.where(retry, 0, es.counter))
    done = es.stage >= n_goals
    g = jnp.minimum(es.stage, task.goal_kind.shape[0] - 1)
    kind = task.goal_kind[g]
    is_pick = (kind == layout.GOAL_ON) | (kind == layout.GOAL_IN)

    # --- the slot object of a pick-and-place goal
    k = task.goal_slot[g]
    sbody = jnp.asarray(idx.slot_body)[k]
    obj_pos, obj_mat = data.xpos[sbody], data.xmat[sbody]
    held = predicates.held(data, idx, task)[k]
    grasp_local = task.slot_grasp[k]
    if is_panda:
        top = predicates.slot_tops(task)[k]
        grasp_local = grasp_local.at[2].set(jnp.maximum(grasp_local[2], top - HAND_CLEARANCE))
    grasp = obj_pos + obj_mat @ grasp_local + es.offset
    rim = task.slot_rim[k]
    use_rim = jnp.array(False)
    rim_yaw = jnp.array(0.0)
    if is_panda:   # a walled object (a bowl is wider than the fingers open): straddle one of its walls
        point, normal = _rim_grasp(core, data, task, k, obj_pos, obj_mat, grasp[2])
        use_rim = rim[0] > 0
        grasp = jnp.where(use_rim, point + obj_mat[:, 2] * task.slot_grasp[k][2] + es.offset, grasp)
        rim_yaw = jnp.arctan2(normal[1], normal[0])        # the fingers close along the wall's normal
    half = task.slot_size[k, 0, :2]
    square = (jnp.abs(half[0] - half[1]) < 0.002) & is_panda
    pinch_yaw = jnp.array(0.0)
    if is_panda:   # a solid: an oblong across its narrow side, a square either way, slid if a neighbour is near
        a_point, a_yaw, a_score = _slide_grasp(core, data, task, k, grasp, obj_mat[:, 0], half, ee_rpy[2])
        b_point, b_yaw, b_score = _slide_grasp(core, data, task, k, grasp, obj_mat[:, 1], half[::-1], ee_rpy[2])
        other = square & (b_score > a_score)
        grasp = jnp.where(use_rim, grasp, jnp.where(other, b_point, a_point))
        pinch_yaw = jnp.where(other, b_yaw, a_yaw)

    # --- its destination: on an object, or a region of a body (table: the world body)
    b = task.goal_obj[g]
    bbody = predicates.object_body(idx, task, b)
    rbody = task.goal_body[g]
    dbody = jnp.where(kind == layout.GOAL_ON, bbody, rbody)
    d_mat = data.xmat[dbody]
    place_local = jnp.where(kind == layout.GOAL_ON,
                            jnp.stack([task.goal_place[g, 0], 0.0, task.obj_top[b]]), task.goal_place[g])
    dest = data.xpos[dbody] + d_mat @ place_local
    # Hand relative to the object's origin: as held, or (once released) where its grasp point is.
    carry = jnp.where(held, ee - obj_pos, obj_mat @ grasp_local)
    place = dest + carry + jnp.array([0.0, 0.0, DROP])
    front = d_mat @ jnp.array([0.0, -1.0, 0.0])
    under_board = task.goal_front[g] & is_pick & is_panda
    if is_panda:
        # Rolled into a region under a board (SHELF_TILT), the stretched arm stopped 4 cm short of the region's
        # centre: the object goes SHELF_IN inside its front bound, and its lowest corner, hanging below its
        # origin as it is rolled, is what comes down to the surface.
        inset = jnp.where(under_board, task.goal_half[g, 1] - SHELF_IN, 0.0) * front
        dest, place = dest + inset, place + inset
        size = task.slot_size[k, 0]                      # half extents, the box's centre size[2] above its origin
        hang = jnp.maximum(jnp.sum(jnp.abs(obj_mat[2]) * size) - obj_mat[2, 2] * size[2], 0.0)
        place = place.at[2].add(jnp.where(under_board & held, hang, 0.0))
    pre = jnp.where(task.goal_front[g], place + FRONT_CLEAR * front, place + jnp.array([0.0, 0.0, HOVER]))
    below = jnp.maximum(carry[2], 0.0)
    clear = task.clear_z + CLEAR
    if is_panda:
        # The Panda clears what lies along its way (to the object, then to the pre-place point), the object it
        # goes to included (its fingers collide: they swept a bowl off the cabinet's top), not every static
        # thing in the scene: a lower way is shorter, and the arm less stretched, within LIBERO's horizons.
        in_hand = is_pick & (es.phase >= 3) & (es.phase <= 6)
        stop = jnp.where(in_hand, pre, jnp.where(es.phase <= 2, grasp, ee))
        way = _way_top(core, data, task, ee, stop, jnp.where(in_hand, k, -1)) + CLEAR
        clear = jnp.where(is_pick, way, clear)
    travel_free = jnp.maximum(es.travel_z, clear)
    travel_held = jnp.maximum(es.travel_z, jnp.maximum(clear, dest[2] + HOVER) + below)
    travel = jnp.where(is_pick & (es.phase >= 3) & (es.phase <= 6), travel_held, travel_free)

    # --- an articulation goal
    a = task.goal_art[g]
    art = jax.tree.map(lambda v: jnp.asarray(v)[a], arts)
    abody = art.body
    handle = data.xpos[abody] + data.xmat[abody] @ art.handle
    aq = q[art.qpos]
    owner_mat = data.xmat[art.owner_body]
    axis = owner_mat @ art.axis
    opening = kind == layout.GOAL_OPEN
    anchor = data.xpos[abody]
    radius = jnp.maximum(jnp.linalg.norm((handle - anchor) - axis * jnp.dot(handle - anchor, axis)), 1e-3)
    # A door's handle stands far from its hinge (a knob's lever tip is near its axis): its front turns with it.
    door = ~art.slide & (radius > DOOR_RADIUS) & is_panda      # (the hand's reports were made without this)
    # A door let go of settles back a little (the microwave's by 0.02 rad, to just below its open threshold).
    open_to = art.open_above + jnp.where(door, DOOR_SETTLE, 0.0)
    aim = jnp.where(opening, jnp.minimum(open_to + OPEN_MARGIN, art.hi - 0.005), art.lo - 0.03)
    slide_wp = handle + axis * jnp.clip(aim - aq, -0.05, 0.05)
    turn = jnp.clip(aim - aq, -TURN_STEP, TURN_STEP)
    hinge_wp = anchor + _rotate(handle - anchor, axis, jnp.clip(turn, -0.06 / radius, 0.06 / radius))
    manip_wp = jnp.where(art.slide, slide_wp, hinge_wp)
    face_mat = jnp.where(door, data.xmat[abody], owner_mat)
    face_out = face_mat @ jnp.array([0.0, -1.0, 0.0])         # out of the fixture's (the door's) front
    if is_panda:
        # The Panda's fingers collide: reach a handle from HANDLE_STANDOFF in front of it (the connect that
        # holds it keeps that offset, env.py), and move the site by where the handle should go next.
        travel_left = jnp.where(art.slide, aim - aq, 0.0) * axis
        handle_reach = _handle_reach(core, data, task, abody, handle, face_out, art.handle_span, travel_left)
        manip_wp = ee + (manip_wp - handle)
        # A door is pushed shut by the hand box's side on its face, PUSH_AT of the way out to its handle: pulled by
        # the handle (0.24 m from the microwave's hinge), the arm came to full stretch at 0.29 rad, short of closed.
        push = door & ~opening
        # It comes down PUSH_STANDOFF off the face (nearer, the hand box landed on the door's top edge), and
        # pushes with the site's way led past the face by the turn still to go.
        face_y = art.part_centre[1] - art.part_half[1]
        push_at = lambda off: data.xmat[abody] @ jnp.stack([PUSH_AT * art.handle[0], face_y - off,  # noqa: E731
                                                            art.handle[2] - PUSH_DROP])
        on_face = push_at(HAND_HALF[1])
        push_turn = jnp.clip(turn, -0.06 / jnp.linalg.norm(on_face[:2]), 0.06 / jnp.linalg.norm(on_face[:2]))
        handle_reach = jnp.where(push, anchor + push_at(PUSH_STANDOFF), handle_reach)
        manip_wp = jnp.where(push, anchor + _rotate(on_face, axis, push_turn), manip_wp)
    else:
        handle_reach = handle
        push = jnp.array(False)
    manip_done = jnp.where(opening, aq > open_to, aq < art.closed_below)
    art_held = data.eq_active[art.eq] if len(idx.art_eq) else jnp.array(False)

    # --- orientation: fingers across the object / handle, then the object turned to its destination
    obj_yaw = _yaw(obj_mat)
    grip_yaw = jnp.where(is_pick, obj_yaw, _yaw(face_mat))
    # With the Panda, a drawer's or a door's handle is taken with the fingers closing along its front (both pads
    # in front of it: closing across it put the inner finger on the microwave's top), a walled object's with
    # them closing across its wall.
    along_front = ~is_pick & (art.slide | door) & is_panda
    q7 = q[idx.robot.arm_qpos[6]] if is_panda else None
    # The Panda's fingers travel along its grip site's x (in yaw), as _slide_grasp chose for a solid (an oblong
    # across its narrow side: the footprint's y, x being the long axis, objects.py); the hand's wider opening
    # takes either side.
    solid = is_pick & is_panda & ~use_rim
    if is_panda:
        # A solid the hand box cannot come down to (a tall neighbour in line with the pinch) is pushed clear first,
        # once per stage, by the closed fingers (_nudge_plan); the plan is kept while it runs (the object moves).
        nudge_z = obj_pos[2] + jnp.clip(0.55 * top, 0.014, 0.03)
        want, plan_from, plan_to, plan_yaw = _nudge_plan(core, data, task, k, grasp, pinch_yaw, obj_pos, obj_mat,
                                                         half, top, nudge_z)
        begin = solid & ~held & ~done & (es.phase == 0) & (es.nudge == 0) & ~es.nudged & want
        es = es.replace(nudge=jnp.where(begin, 1, es.nudge),
                        nudge_from=jnp.where(begin, plan_from, es.nudge_from),
                        nudge_to=jnp.where(begin, plan_to, es.nudge_to),
                        nudge_yaw=jnp.where(begin, plan_yaw, es.nudge_yaw),
                        counter=jnp.where(begin, 0, es.counter))
        nudging = (es.nudge > 0) & ~done
    else:
        nudging = jnp.array(False)
    grip_goal = ee_rpy[2] + jnp.where(is_pick & use_rim, _turn(rim_yaw - ee_rpy[2], np.pi, q7),
                                      jnp.where(along_front, _turn(grip_yaw - ee_rpy[2], np.pi, q7),
                                                jnp.where(solid, _turn(pinch_yaw - ee_rpy[2], np.pi, q7),
                                                          _turn(grip_yaw - ee_rpy[2], np.pi / 2, q7))))
    d_yaw = _yaw(d_mat)
    # With the Panda, a square footprint (a bowl, a can) is aligned modulo a quarter turn (it looks the same),
    # which keeps the wrist's turns short; the hand keeps its half-turn alignment (its reports were made so).
    if is_panda:
        base = jnp.asarray(core.spec.base_pos, jnp.float32)

        def square_room(site_xy, turns):
            yaws = ee_rpy[2] + turns
            points = jnp.concatenate([site_xy, jnp.full((turns.shape[0], 1), place[2])], -1)
            dirs = jnp.stack([jnp.cos(yaws), jnp.sin(yaws), jnp.zeros_like(yaws)], -1)
            return _grasp_room(core, data, task, k, points, dirs, place[2], False, skip_body=dbody)
        square_turn = _square_turn(d_yaw - obj_yaw, q7, carry, dest, base, square_room)
    else:
        square_turn = 0.0
    align_goal = ee_rpy[2] + jnp.where(square, square_turn, _turn(d_yaw - obj_yaw, np.pi, q7))
    if is_panda:
        # Set onto something (the table's regions included), or into a fixture's region its footprint fits turned
        # (a drawer), an oblong object may stand across its alignment if the hand box, long along the fingers'
        # travel, has no room above the place point the aligned way (it met a mug on the plate beside the
        # pudding's region, and the cabinet's top board over its open top drawer); the destination itself (the
        # drawer) is not counted. Into an object (a basket) it keeps the alignment.
        across_goal = ee_rpy[2] + _turn(d_yaw + np.pi / 2 - obj_yaw, np.pi, q7)
        yaws = jnp.stack([align_goal, across_goal])
        travel_dirs = jnp.stack([jnp.cos(yaws), jnp.sin(yaws), jnp.zeros(2)], -1)
        place_room = _grasp_room(core, data, task, k, jnp.broadcast_to(place, (2, 3)), travel_dirs, place[2], False,
                                 skip_body=dbody)
        onto = (kind == layout.GOAL_ON) | (rbody == 0)        # onto an object, or into a region of the table
        fixture_bodies = np.concatenate([np.asarray(idx.fixture_body).reshape(-1), np.asarray(idx.art_body)])
        into_fixture = (kind == layout.GOAL_IN) & jnp.any(rbody == jnp.asarray(fixture_bodies, jnp.int32))
        fits_across = (half[1] <= task.goal_half[g, 0]) & (half[0] <= task.goal_half[g, 1])
        cross = ((onto | (into_fixture & fits_across)) & ~square & (place_room[0] < RIM_CLEAR)
                 & (place_room[1] > place_room[0]))
        # A solid set under a board stands across too: its pinch's travel along the front, about which the hand
        # rolls its box out of the fixture.
        align_goal = jnp.where(cross | (under_board & ~use_rim), across_goal, align_goal)
    carrying = is_pick & (es.phase >= 3) & (es.phase <= 6)
    if is_panda:
        # The Panda turns a carried object once it is up at travel height, and in place before carrying it on
        # if the turn is large: an object held by its wall swings around the grip site, and lower down it
        # swept into tall fixtures (a plate into the cabinet beside it).
        carrying = carrying & ((es.phase >= 4) | (ee[2] > travel - 0.05))
        turn_first = (es.phase == 4) & (jnp.abs(align_goal - ee_rpy[2]) > TURN_IN_PLACE)
    else:
        turn_first = jnp.array(False)
    # The Panda keeps its grip's yaw while it pulls or pushes a drawer (the connect holds a point, and a handle
    # taken off its centre turned the hand box into the drawer above), and turns it with a door it opens or
    # pushes shut: the hand box, long along the door's face, met the face with its end as the door turned.
    gripping = (es.phase <= 2) | ((es.phase == 3) & (art.slide | door) & ~is_pick & is_panda)
    yaw_goal = jnp.where(gripping, grip_goal + es.rot_bias[2], jnp.where(carrying, align_goal, ee_rpy[2]))
    if is_panda:
        yaw_goal = jnp.where(nudging, ee_rpy[2] + _turn(es.nudge_yaw - ee_rpy[2], np.pi, q7) + es.rot_bias[2],
                             yaw_goal)

    # --- waypoints per phase
    target = jnp.where(is_pick, grasp, handle_reach)
    above = lambda p, z: jnp.concatenate([p[:2], z[None]])  # noqa: E731
    lift = above(ee, travel)
    opened_at = place
    if is_panda:
        # Once let go, a rim-held object's grasp point is no longer where the site is (its carry falls back to
        # the centre grasp), so the Panda opens where it let go and backs off by the pre-place offset from there
        # (moving toward the new place point dragged a plate out of its region with the inner finger).
        opened_at = es.release
        pre_retreat = es.release + (pre - place)
    else:
        pre_retreat = pre
    let_go = handle_reach + jnp.array([0.0, 0.0, 0.06])
    if is_panda:
        # Back off the fixture's face as well as up: rising straight from a closed drawer's handle, the hand box
        # met the cabinet's top board, which overhangs the drawer fronts.
        let_go = let_go + HANDLE_BACKOFF * face_out
    retreat = jnp.where(is_pick, pre_retreat, let_go)
    stay = lambda p: jnp.where(is_pick, p, ee)  # noqa: E731  (phases 4-6 are pick-and-place only)
    approach, carry_to = above(target, travel), above(jnp.where(turn_first, ee, pre), travel)
    if is_panda:   # up first, then across (the way's height may rise at a new stage)
        low = is_pick & (ee[2] < travel - 0.03)
        approach = jnp.where(low, above(ee, travel), approach)
        carry_to = jnp.where(low, above(ee, travel), carry_to)
    wps = jnp.stack([approach, target, target, jnp.where(is_pick, lift, manip_wp),
                     stay(carry_to), stay(pre), stay(place),
                     jnp.where(is_pick, opened_at, ee), retreat, lift])
    wp = wps[es.phase]
    if is_panda:
        nudge_wps = jnp.stack([ee, above(es.nudge_from, travel), es.nudge_from, es.nudge_to, above(ee, travel)])
        wp = jnp.where(nudging, nudge_wps[es.nudge], wp)
    err = wp - ee
    dist = jnp.linalg.norm(err)
    xy_err = jnp.linalg.norm(err[:2])

    roll_goal = es.rot_bias[0] + (PANDA_ROLL if is_panda else 0.0)
    if is_panda:
        radial = ee[:2] - base[:2]
        out = radial / jnp.maximum(jnp.linalg.norm(radial), 1e-6)
        need = jnp.clip((TILT_REACH - jnp.linalg.norm(radial)) / TILT_RAMP, 0.0, 1.0)
        # a roll of phi past pi moves the wrist by 0.21 sin(phi) along the site's y: lean it outward
        roll_goal = roll_goal + jnp.where(solid & ~done, TILT_MAX * need * jnp.dot(ee_rot[:2, 1], out), 0.0)
        # into a region under a board, from the carry until it has backed out: the wrist out of the front
        rolled = under_board & (es.phase >= 4) & (es.phase <= 8) & ~done
        roll_goal = roll_goal + jnp.where(rolled, SHELF_TILT * jnp.dot(ee_rot[:2, 1], front[:2]), 0.0)
        # a pushing hand leans its wrist the way it pushes (its hand box over the object, off what is behind it)
        nudge_way = es.nudge_to[:2] - es.nudge_from[:2]
        nudge_way = nudge_way / jnp.maximum(jnp.linalg.norm(nudge_way), 1e-6)
        roll_goal = roll_goal + jnp.where(nudging & (es.nudge >= 2), NUDGE_LEAN * jnp.dot(ee_rot[:2, 1], nudge_way),
                                          0.0)
    pitch_goal = es.rot_bias[1]
    if is_panda:
        # A walled object near the base: the hand leans about the horizontal tangent (roll and pitch as the site's
        # axes share it), its wrist out. Upright there the forearm stood vertical over the hand (joint 6 near pi,
        # joints 5 and 7 about one axis): joint 5 drifted and drove joint 7 into its stop (a bowl on the stove).
        tangent = jnp.stack([-out[1], out[0], 0.0])
        d_roll, d_pitch = lean_about(tangent, jnp.where(use_rim & is_pick & ~done, RIM_LEAN * need, 0.0), ee_rot)
        roll_goal, pitch_goal = roll_goal + d_roll, pitch_goal + d_pitch
    rot_goal = jnp.stack([roll_goal, pitch_goal, yaw_goal])
    # Yaw goals are the site's yaw plus a chosen turn, which may exceed half a turn (to spare joint 7 or to end
    # nearer the base): its error is that turn, not wrapped (wrapping would send a turn of pi either way).
    rot_err = _wrap(rot_goal - ee_rpy, 2 * np.pi).at[2].set(yaw_goal - ee_rpy[2])

    waiting = (es.phase == 2) | (es.phase == 7)
    phase_done = jnp.stack([
        (xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.15),
        dist < TOL_FINE,
        es.counter >= wait,
        jnp.where(is_pick, ee[2] > travel - 0.02, manip_done),
        ~is_pick | ((xy_err < TOL_COARSE) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.1)),
        ~is_pick | ((dist < TOL_COARSE) & (~under_board | (jnp.abs(rot_err[0]) < 0.1))),
        ~is_pick | (dist < TOL_FINE) | (is_panda & (es.counter >= PLACE_PATIENCE) & (dist < PLACE_NEAR)),
        es.counter >= wait,
        dist < TOL_COARSE,
        ee[2] > travel - 0.03,
    ])[es.phase]
    gripper = jnp.where((es.phase >= 2) & (es.phase <= 6), 1.0, -1.0)
    if is_panda:
        # A push holds phase 0 while it runs: over its start, down beside the object, across, and straight up
        # again before the fingers open and turn to the pinch (turning low, they swept the book on).
        stalled = (es.nudge >= 2) & (es.nudge <= 3) & (es.counter >= NUDGE_PATIENCE)
        nudge_done = jnp.stack([
            jnp.array(False),
            (xy_err < NUDGE_XY_TOL) & (jnp.abs(err[2]) < 0.02) & (jnp.abs(rot_err[2]) < 0.1),
            dist < TOL_FINE,
            dist < TOL_COARSE,
            ee[2] > travel - 0.03,
        ])[es.nudge]
        phase_done = phase_done & ~nudging
        gripper = jnp.where(nudging, 1.0, gripper)

    key, k_noise = jax.random.split(es.key)
    fine = (es.phase == 1) | (es.phase == 6) | waiting | (nudging & (es.nudge >= 2))
    noise = jax.random.normal(k_noise, (6,)) * noise_scale * jnp.where(fine, 0.02, 0.08)
    trans = jnp.clip(err / ACTION_SCALE[:3] * (PANDA_GAIN if is_panda else 1.0), -1, 1)
    hold = jnp.array(False)
    if is_panda:
        descent = jnp.where(nudging, es.nudge == 2, is_pick & (es.phase == 1))
        hold = (descent & (xy_err > DESCENT_XY_TOL) & (err[2] < 0) & (err[2] > -DESCENT_HOLD)
                & (es.counter < DESCENT_HOLD_STEPS))
        trans = trans.at[2].set(jnp.where(hold, 0.0, trans[2]))
        # A straight elbow is OSC_POSE's singular posture: with the hand held upright below the wrist, a pull
        # toward the base presses the elbow into its limit, and a bowl grasped 0.73 m out stayed there. Rising
        # alone, up to UNLOCK_RISE above the travel height, bends it; the way in is open after that.
        straight = q[idx.robot.arm_qpos[3]] > ELBOW_STRAIGHT
        inward = jnp.dot(err[:2], ee[:2] - base[:2]) < 0
        unlock = (is_pick & (es.phase >= 3) & (es.phase <= 5) & straight & inward
                  & (ee[2] < travel + UNLOCK_RISE))
        trans = jnp.where(unlock, jnp.array([0.0, 0.0, 1.0]), trans)
    rot = jnp.clip(rot_err / ACTION_SCALE[3:], -1, 1)
    action = jnp.concatenate([trans, rot]) + noise
    action = jnp.where(waiting, action * jnp.array([1, 1, 1, 0, 0, 0]), action)
    action = jnp.concatenate([jnp.clip(action, -1, 1), gripper[None]])
    action = jnp.where(done, jnp.concatenate([jnp.zeros(6), jnp.array([-1.0])]), action)

    next_phase = jnp.where(phase_done, es.phase + 1, es.phase)
    lost = (es.phase >= 3) & (es.phase <= 6) & ~jnp.where(is_pick, held, art_held | push)   # a push holds nothing
    next_phase = jnp.where(lost, 0, next_phase)
    stage_done = phase_done & (es.phase == N_PHASES - 1)
    new = es.replace(
        stage=jnp.where(stage_done & ~done, es.stage + 1, es.stage),
        phase=jnp.where(stage_done, 0, next_phase),
        counter=jnp.where(((waiting | (es.phase == 6)) & ~phase_done) | done | hold, es.counter + 1,
                          jnp.where((es.phase == 1) & ~phase_done, es.counter, 0)),
        release=jnp.where(phase_done & (es.phase == 6), ee, es.release),
        key=key)
    if is_panda:
        ended = nudging & nudge_done & (es.nudge == 4)
        counting = nudging & (((es.nudge == 2) & (err[2] > -DESCENT_HOLD)) | (es.nudge == 3)) & ~nudge_done
        same_stage = new.stage == stage_in          # a new stage (one the push itself made hold) starts afresh
        new = new.replace(
            nudge=jnp.where(ended | ~same_stage, 0, jnp.where(nudging & stalled, 4,
                                                              jnp.where(nudging & nudge_done, es.nudge + 1, es.nudge))),
            nudged=(es.nudged | ended) & same_stage,
            counter=jnp.where(nudging, jnp.where(counting, es.counter + 1, 0), new.counter))
    return action.astype(jnp.float32), new


@per_scene.cache
def policy(core: Core, noise_scale: float = 1.0):
    """Jitted (EnvState, ExpertState) -> (actions [N, 7], ExpertState) of one scene, built once per
    (core, noise_scale) and released with the compiled scene (see per_scene.cache)."""
    def act(state: EnvState, es: ExpertState):
        per_world = jax.vmap(lambda d, t, e: _world_action(core, d, t, e, noise_scale))
        return per_world(state.data, state.task, es)
    return compiling.jit(act)


def run(env, task_ids, init_ids, rng, *, max_steps: int | None = None, observe: bool = False,
        variation=None, noise_scale: float = 1.0, on_step=None):
    """Roll the expert out in a batch (one scene) until every world succeeded or `max_steps` passed.

    Returns dict: success bool [N], length int [N] (steps up to and including the first success),
    and with observe=True also `observations` (list over steps of numpy obs dicts) and `actions`
    (numpy [steps, N, 7]); observations[t] is what the policy saw before actions[t].
    """
    k_reset, k_expert = jax.random.split(rng)
    state = env.reset(k_reset, task_ids, init_ids, variation=variation)
    n = len(np.asarray(task_ids))
    es = init(k_expert, n, noise_scale)
    act = policy(env.core_of(state.scene), noise_scale)
    max_steps = max_steps or env.max_steps()
    success = np.zeros(n, bool)
    length = np.full(n, max_steps, np.int32)
    observations, actions = [], []
    for t in range(max_steps):
        if observe:
            observations.append(jax.device_get(env.observe(state)))
        action, es = act(state, es)
        state = env.step(state, action)
        if observe:
            actions.append(np.asarray(action))
        ok = np.asarray(env.success(state))
        newly = ok & ~success
        length[newly] = t + 1
        success |= ok
        if on_step is not None:
            on_step(t)
        if success.all():
            break
    out = dict(success=success, length=length, state=state)
    if observe:
        out.update(observations=observations, actions=np.stack(actions))
    return out

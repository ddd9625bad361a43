"""The Panda expert's grasp geometry, checked on the object models themselves (no simulation): where its open
fingers go when they pinch a walled object's wall, and which way it turns a square object it carries; and the
moving parts its clearance counts, against MuJoCo's kinematics (no stepping)."""

import copy
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from geovla_jax.sim import env as env_lib
from geovla_jax.sim import expert, objects

WALLED = sorted(name for name, model in objects.CATEGORIES.items() if model.rim[0] > 0)


def _finger_boxes(point, normal, grasp_z):
    """The two open fingers as axis-aligned boxes (lo, hi) in the object's frame, straddling `point`."""
    tangent = np.array([-normal[1], normal[0], 0.0])
    mid, half_n = np.mean(expert.FINGER_SPAN), np.ptp(expert.FINGER_SPAN) / 2
    half = np.abs(normal) * half_n + np.abs(tangent) * expert.FINGER_HALF
    boxes = []
    for side in (-1.0, 1.0):
        centre = point + side * mid * normal
        lo, hi = centre - half, centre + half
        lo[2], hi[2] = grasp_z - expert.FINGER_DEPTH, grasp_z + 0.05
        boxes.append((lo, hi))
    return boxes


def _overlap(a, b, margin=0.0):
    return bool(np.all(a[0] < b[1] + margin) and np.all(b[0] < a[1] + margin))


def _part_box(part):
    return np.asarray(part.pos) - np.asarray(part.size), np.asarray(part.pos) + np.asarray(part.size)


def _candidates(model):
    points, normals = (np.asarray(v) for v in expert.rim_candidates(np.asarray(model.rim, np.float32)))
    for w, allowed in enumerate(model.rim_walls):
        for point in points[w]:
            yield w, allowed, point, normals[w]


def _straddled(model, point):
    """Index of the part (not the floor) whose footprint holds `point`: the wall the fingers pinch."""
    inside = [i for i, p in enumerate(model.parts[1:], 1)
              if np.all(np.abs(point[:2] - np.asarray(p.pos[:2])) <= np.asarray(p.size[:2]) + 1e-9)]
    assert inside, f"pinch point {point} lies on no wall"
    return inside[0]


@pytest.mark.parametrize("name", WALLED)
def test_rim_pinch_points_leave_the_fingers_clear_of_the_objects_other_parts(name):
    """Every candidate on an allowed wall: the open fingers touch neither the walls across (the ends of the wall
    they pinch stay RIM_END inside) nor a handle; the fingertips stay above the floor and the pads meet the wall."""
    model = objects.CATEGORIES[name]
    grasp_z = model.grasp[2]
    floor_top = model.parts[0].pos[2] + model.parts[0].size[2]
    for w, allowed, point, normal in _candidates(model):
        if not allowed:
            continue
        wall = _straddled(model, point)
        for finger in _finger_boxes(point, normal, grasp_z):
            for i, part in enumerate(model.parts[1:], 1):
                box = _part_box(part)
                if i == wall or box[1][2] - box[0][2] < 0.002:       # the pinched wall; flat decals
                    continue
                assert not _overlap(finger, box, margin=0.004), (name, w, point, i)
        wall_top = model.parts[wall].pos[2] + model.parts[wall].size[2]
        assert grasp_z - expert.FINGER_DEPTH > floor_top + 0.002, (name, "fingertips on the floor")
        pad = min(wall_top, grasp_z + expert.PAD_SPAN[1]) - max(floor_top, grasp_z + expert.PAD_SPAN[0])
        assert pad >= 0.005, (name, f"pads meet the wall over {pad * 1000:.1f} mm only")


def test_the_pans_handle_wall_is_excluded_because_the_fingers_would_meet_the_handle():
    model = objects.CATEGORIES["chefmate_8_frypan"]
    handle = _part_box(model.parts[-1])
    hits = {w: False for w in range(4)}
    for w, _, p, n in _candidates(model):
        hits[w] |= any(_overlap(f, handle) for f in _finger_boxes(p, n, model.grasp[2]))
    assert hits[0] and not model.rim_walls[0]                   # +x: the handle's side, and excluded
    assert not any(hit for w, hit in hits.items() if model.rim_walls[w])


def _site_after(turn, carry, dest):
    c, s = np.cos(turn), np.sin(turn)
    return dest[:2] + np.array([c * carry[0] - s * carry[1], s * carry[0] + c * carry[1]])


def test_a_square_object_held_by_its_far_wall_is_turned_to_put_the_site_nearest_the_base():
    base, dest = np.array([-0.66, 0.0, 0.0]), np.array([-0.05, 0.21, 0.0])
    carry = np.array([0.054, 0.0, 0.02])                         # held by the wall away from the base
    turn = float(expert._square_turn(0.0, -0.86, carry, dest, base))
    site = _site_after(turn, carry, dest)
    options = [_site_after(k * np.pi / 2, carry, dest) for k in range(4)]
    assert np.linalg.norm(site - base[:2]) == pytest.approx(min(np.linalg.norm(o - base[:2]) for o in options),
                                                            abs=1e-5)
    assert abs(abs(turn) - np.pi) < 1e-5                         # a half turn: the near wall ends up the far one
    assert abs(-0.86 - turn) <= expert.WRIST_SOFT_LIMIT          # the way that keeps joint 7 off its stop


def test_a_square_turn_keeps_joint_7_inside_its_soft_limit_when_it_can():
    base, dest, carry = np.zeros(3), np.array([0.5, 0.0, 0.0]), np.array([-0.04, 0.0, 0.0])  # already nearest
    for q7 in (-2.0, 0.0, 2.0):
        for delta in (-1.2, 0.3, 1.4):
            turn = float(expert._square_turn(delta, q7, carry, dest, base))
            assert abs(q7 - turn) <= expert.WRIST_SOFT_LIMIT + 1e-6, (q7, delta, turn)
            assert abs((turn - delta) / (np.pi / 2) - round((turn - delta) / (np.pi / 2))) < 1e-5   # same look


def test_a_square_turn_gives_up_the_nearest_site_when_the_hand_box_would_meet_a_board_there():
    """A bowl held by its wall (the hand box long along the wall's normal, as the fingers travel) put into a
    drawer whose cabinet faces the base, the cabinet's top board 5 cm past the bowl's centre: held by the wall
    toward the base (the nearest site) the hand box reaches 5.7 cm past the centre, into the board's footprint.
    With the hand box's room counted (expert.room, the clearance the expert measures) the turn taken leaves it
    clear, held by a side wall; without it, the nearest site is taken."""
    base, dest = np.array([-0.66, 0.0, 0.0]), np.array([-0.1, 0.05, 0.0])
    carry = np.array([0.0, -0.045, 0.02])                        # held by its -y wall: the fingers travel along y
    board = (jnp.array([[-0.1 + 0.05 + 0.1, 0.05, 0.0]]), jnp.eye(3)[None], jnp.array([[0.1, 0.2]]))

    def room_at(site_xy, turns):
        yaws = np.pi / 2 + turns
        normals = jnp.stack([jnp.cos(yaws), jnp.sin(yaws), jnp.zeros_like(yaws)], -1)
        points = jnp.concatenate([site_xy, jnp.zeros((turns.shape[0], 1))], -1)
        return expert.room(*board, jnp.array([True]), points, normals, expert.HAND_ALONG, expert.HAND_ACROSS)

    nearest = float(expert._square_turn(0.0, 0.0, carry, dest, base))
    np.testing.assert_allclose(_site_after(nearest, carry, dest), dest[:2] - (0.045, 0.0), atol=1e-6)
    assert float(room_at(jnp.asarray(_site_after(nearest, carry, dest))[None], jnp.array([nearest]))[0]) == 0.0
    turn = float(expert._square_turn(0.0, 0.0, carry, dest, base, room_at))
    site = _site_after(turn, carry, dest)
    assert abs(site[0] - dest[0]) < 1e-6                         # a side wall
    assert float(room_at(jnp.asarray(site)[None], jnp.array([turn]))[0]) > 0.01


def test_a_rim_pinch_is_the_nearest_the_base_outside_the_arms_inner_reach_and_room_comes_first():
    """Pinches near the base (the black bowl on the stove): those inside REACH_MIN (where the arm folds onto joint
    4's limit) lose to the nearest one outside it; with every one inside, the least inside is taken; with every
    one outside, simply the nearest; one with room beats one without, wherever it is, and fingers with a little
    room beat fingers on something, whatever the hand box's; where the fingers lack room at every wall, the hand
    box's room counts too, more than its distance."""
    base = jnp.array([0.24, 0.30, 0.34, 0.37])               # four candidates' distances from the base
    room = jnp.full(4, expert.RIM_CLEAR)
    allowed = jnp.ones(4, bool)
    choice = lambda clear, b, ok=allowed, hand=None: int(expert.rim_choice(  # noqa: E731
        clear, clear if hand is None else hand, b, ok))
    assert expert.REACH_MIN > 0.30
    assert choice(room, base) == 2                          # 0.34: the nearest outside REACH_MIN
    assert choice(room, base + 0.2) == 0                    # all outside: simply the nearest
    assert choice(room, base - 0.1) == 3                    # all inside: the least inside
    assert choice(room.at[3].set(0.0), base - 0.1) == 2
    assert choice(room, base, allowed.at[3].set(False).at[2].set(False)) == 1
    # the bowl by the wine bottle (libero_goal): every wall's fingers within 2 mm of something, the hand box
    # roomy only at the third, which is 4 cm farther than the nearest
    far = jnp.array([0.532, 0.55, 0.573, 0.58])
    cramped = jnp.array([0.0, 0.0, 0.002, 0.0])
    assert choice(cramped, far, hand=cramped) == 2            # the one wall whose fingers land on nothing
    assert choice(cramped.at[2].set(0.0), far, hand=cramped.at[2].set(0.0)) == 0   # none: the nearest
    # the bowl by the cream cheese (libero_goal 8): the hand box roomy at a wall whose outer finger is on the
    # cheese, a wall with 4 mm for the fingers (and as little for the hand box) beside it
    assert choice(jnp.array([0.0, 0.0043]), jnp.array([0.557, 0.557]), ok=jnp.ones(2, bool),
                  hand=jnp.array([0.038, 0.0043])) == 1
    assert choice(cramped, far, hand=jnp.array([0.0, 0.0, 0.035, 0.019])) == 2   # the roomy hand box
    assert choice(jnp.zeros(4), far, hand=jnp.zeros(4)) == 0
    # the bowl between the wine bottle and the open top drawer (libero_goal 3): no finger room anywhere; the
    # nearest wall put the hand box on the drawer, a wall 2.7 cm farther leaves it 1.7 cm
    assert choice(jnp.zeros(2), jnp.array([0.523, 0.55]), ok=jnp.ones(2, bool), hand=jnp.array([0.0, 0.017])) == 1


OBLONG = sorted(name for name, model in objects.CATEGORIES.items()
                if model.rim[0] == 0 and abs(model.parts[0].size[0] - model.parts[0].size[1]) >= 0.002)


@pytest.mark.parametrize("name", OBLONG)
def test_slid_and_slanted_pinches_keep_both_pads_on_the_long_faces(name):
    """Every allowed candidate pinch of an oblong solid: the fingers open wide enough for its chord, and both
    pads (where they meet the long faces, either side of a slanted pinch's site) stay inside its ends."""
    hx, hy = objects.CATEGORIES[name].parts[0].size[:2]
    offsets, slants, ok = (np.asarray(v) for v in expert.slide_candidates((hx, hy)))
    assert ok[(offsets == 0) & (slants == 0)].all()             # the square-on centre pinch is always there
    for offset, slant in zip(offsets[ok], slants[ok]):
        chord = 2 * hy / np.cos(slant)
        assert chord <= (expert.MAX_PINCH if slant else 2 * expert.FINGER_SPAN[0]) + 1e-6, (name, slant, chord)
        contacts = offset + np.array([-1, 1]) * hy * np.tan(slant)
        assert np.all(np.abs(contacts) + expert.FINGER_HALF + expert.SLIDE_KEEP <= hx + 1e-6), (name, offset, slant)


def test_butter_may_be_pinched_slanted_but_not_the_wide_cookie_box():
    _, butter_slants, butter_ok = (np.asarray(v) for v in expert.slide_candidates((0.04, 0.0225)))
    assert {round(float(v), 2) for v in butter_slants[butter_ok]} == {round(float(v), 2) for v in expert.SLANTS}
    _, cookie_slants, cookie_ok = (np.asarray(v) for v in expert.slide_candidates((0.06, 0.04)))
    assert not np.any(cookie_slants[cookie_ok])                  # 8 cm across: only square-on


def test_room_is_the_gap_from_the_swept_footprint_to_the_nearest_counted_box():
    pos = np.array([[0.3, 0.0, 0.0], [0.0, -0.2, 0.0]], np.float32)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    mat = np.stack([np.eye(3, dtype=np.float32), quarter])         # the second box turned a quarter
    half = np.array([[0.02, 0.03], [0.05, 0.01]], np.float32)       # ... so its y half is 0.05 in the world
    point = np.zeros((1, 3), np.float32)
    along, across = np.linspace(-0.1, 0.1, 5, dtype=np.float32), np.array([-0.03, 0.0, 0.03], np.float32)
    x_dir, y_dir = np.array([[1.0, 0, 0]], np.float32), np.array([[0, 1.0, 0]], np.float32)
    both = np.array([True, True])
    # Footprint along x (|x| <= 0.1, |y| <= 0.03): 0.3 - 0.02 - 0.1 to the first box, 0.2 - 0.05 - 0.03 to
    # the second; along y (|x| <= 0.03, |y| <= 0.1): 0.3 - 0.02 - 0.03, and 0.2 - 0.05 - 0.1.
    assert float(expert.room(pos, mat, half, both, point, x_dir, along, across)[0]) == pytest.approx(0.12, abs=1e-6)
    assert float(expert.room(pos, mat, half, both, point, y_dir, along, across)[0]) == pytest.approx(0.05, abs=1e-6)
    first = np.array([True, False])
    assert float(expert.room(pos, mat, half, first, point, y_dir, along, across)[0]) == pytest.approx(0.25, abs=1e-6)
    assert np.isinf(float(expert.room(pos, mat, half, ~both, point, y_dir, along, across)[0]))


def _corners(model, data, g, signs):
    return data.geom_xpos[g] + (signs * model.geom_size[g]) @ data.geom_xmat[g].reshape(3, 3).T


def test_the_clearance_counts_moving_parts_where_mujoco_puts_their_colliding_geoms():
    """Every drawer of a scene is one more box in expert._entities (an open drawer reaches out of its cabinet's
    footprint). With the parts opened and the fixtures turned, each of its colliding geoms, as MuJoCo's kinematics
    places it, lies inside its box, and the box is no larger than they are (the microwave's door, which turns, as
    well); a part with no colliding geom (the stove's knob) is not counted."""
    env = env_lib.make_env("libero_90", image_size=32, robot="panda")
    counted = {}
    for scene_name in ("KITCHEN_SCENE5", "KITCHEN_SCENE6", "KITCHEN_SCENE3"):   # drawers; a door; a stove's knob
        core = env.core_of(scene_name)
        tables, _ = env.task_tables(scene_name)
        task = jax.tree.map(lambda v: jnp.asarray(v[0]), tables)
        model = copy.deepcopy(core.model)
        for k, body in enumerate(np.asarray(core.index.fixture_body).reshape(-1)):
            model.body_pos[body] = (0.1 * k, 0.25, 0.0)
            model.body_quat[body] = (np.cos(0.35), 0.0, 0.0, np.sin(0.35))       # yaw 0.7 rad
        data = mujoco.MjData(model)
        arts = core.arts
        data.qpos[arts.qpos] = arts.hi
        mujoco.mj_kinematics(model, data)
        state = types.SimpleNamespace(xpos=jnp.asarray(data.xpos), xmat=jnp.asarray(data.xmat.reshape(-1, 3, 3)))
        bodies, pos, mat, half, height, there = (np.asarray(v) for v in expert._entities(core, state, task))
        A = len(arts.body)
        for a, body in enumerate(arts.body):
            e = len(pos) - A + a
            assert bodies[e] == body
            geoms = [g for g in np.flatnonzero(model.geom_bodyid == body)
                     if model.geom_contype[g] or model.geom_conaffinity[g]]
            counted[scene_name] = counted.get(scene_name, 0) + bool(there[e])
            assert bool(there[e]) == bool(geoms)
            if not geoms:
                continue
            signs = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
            corners = np.concatenate([_corners(model, data, g, signs) for g in geoms])
            local = (corners - pos[e]) @ mat[e]
            np.testing.assert_allclose(np.abs(local[:, :2]).max(0), half[e], atol=1e-5)
            np.testing.assert_allclose(local[:, 2].max(), height[e], atol=1e-5)
    assert counted == {"KITCHEN_SCENE5": 3, "KITCHEN_SCENE6": 1, "KITCHEN_SCENE3": 0}


def test_a_drawer_handle_is_taken_along_its_bar_where_the_hand_box_clears_a_bottle_all_the_way_in():
    """libero_90 22 (close the bottom drawer): a wine bottle stands beside the open drawer's handle. The hand box,
    long along the handle bar, taken at the bar's centre would overlap the bottle's footprint; the reach chosen
    slides along the bar, away from the bottle, until the box clears it at every point of the way the drawer
    still has to go. That point is beyond GRASP_RADIUS of the handle's centre but within it of the bar, as the
    env measures a handle grasp. With the bottle out of the way the centre is taken."""
    env = env_lib.make_env("libero_90", image_size=32, robot="panda")
    core = env.core_of("KITCHEN_SCENE4")
    tables, _ = env.task_tables("KITCHEN_SCENE4")
    task = jax.tree.map(lambda v: jnp.asarray(v[0]), tables)
    model, arts = copy.deepcopy(core.model), core.arts
    cabinet = int(arts.owner_body[0])
    yaw = 0.4
    model.body_pos[cabinet] = (0.05, 0.25, 0.0)
    model.body_quat[cabinet] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    model.body_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "wine_rack_1")] = (1.5, 1.0, 0.0)   # away
    body = {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("akita_black_bowl_1", "wine_bottle_1")}
    bottle = model.body_mocapid[body["wine_bottle_1"]]      # objects a task does not move are mocap bodies
    bottle_half = 0.0355                                     # its footprint's half side (task.ent_half)
    a = 2                                                    # the bottom drawer, opened 0.15 m
    data = mujoco.MjData(model)
    data.mocap_pos[model.body_mocapid[body["akita_black_bowl_1"]]] = (1.5, 2.0, 0.0)
    data.mocap_quat[bottle] = model.body_quat[cabinet]
    data.qpos[arts.qpos[a]] = 0.15
    travel_left = (arts.lo[a] - 0.03 - 0.15) * np.asarray(arts.axis[a])      # closing, in the cabinet's frame

    def reach_with_bottle_at(along, out):
        mujoco.mj_kinematics(model, data)
        rot = data.xmat[cabinet].reshape(3, 3)
        handle = data.xpos[arts.body[a]] + data.xmat[arts.body[a]].reshape(3, 3) @ arts.handle[a]
        data.mocap_pos[bottle] = handle + rot @ np.array([along, -out, 0.0]) - np.array([0, 0, handle[2]])
        mujoco.mj_kinematics(model, data)
        state = types.SimpleNamespace(xpos=jnp.asarray(data.xpos), xmat=jnp.asarray(data.xmat.reshape(-1, 3, 3)))
        reach = expert._handle_reach(core, state, task, int(arts.body[a]), jnp.asarray(handle),
                                     jnp.asarray(-rot[:, 1]), float(arts.handle_span[a]),
                                     jnp.asarray(rot @ travel_left))
        return np.asarray(reach), handle, rot

    def hand_box_meets_bottle(slide, bottle_local, rot):
        for t in np.linspace(0.0, 1.0, 11):
            centre = np.array([slide, -expert.HANDLE_STANDOFF + t * travel_left[1]])
            gap = np.abs(centre - bottle_local) - (np.asarray(expert.HAND_HALF) + bottle_half)
            if (gap < 0).all():
                return True
        return False

    # The bottle's centre 11.5 cm along the bar from the handle, 3 cm toward the cabinet (beside the handle), or
    # 8 cm (clear of the hand box where it takes the handle, in its way as the drawer closes).
    for out in (0.03, 0.08):
        reach, handle, rot = reach_with_bottle_at(-0.115, -out)
        local = rot.T @ (reach - handle)
        np.testing.assert_allclose(local[1:], (-expert.HANDLE_STANDOFF, 0.0), atol=1e-6)
        assert hand_box_meets_bottle(0.0, np.array([-0.115, out]), rot)         # the centre would meet it
        assert local[0] > 0 and not hand_box_meets_bottle(local[0], np.array([-0.115, out]), rot)
        bars = jnp.asarray(rot[:, :1].T)
        site, centre = jnp.asarray(reach), jnp.asarray(handle[None])
        assert np.linalg.norm(reach - handle) > env_lib.GRASP_RADIUS
        span = jnp.asarray([arts.handle_span[a]])
        assert float(env_lib.handle_distance(site, centre, bars, span)[0]) < env_lib.GRASP_RADIUS

    reach, handle, rot = reach_with_bottle_at(-0.4, 0.3)     # far off
    np.testing.assert_allclose(rot.T @ (reach - handle), (0.0, -expert.HANDLE_STANDOFF, 0.0), atol=1e-6)


def test_a_hand_holding_an_object_takes_no_handle_but_keeps_one_it_took():
    """libero_90 25 (the black bowl onto the cabinet, the bottom drawer open beside it): lifting the bowl, the
    closed fingers passed within GRASP_RADIUS of the drawer's bar, the connect switched on and the drawer held
    the bowl down. Here the cabinet is set so the bar lies 2 cm in front of the grip site, the fingers closed."""
    env = env_lib.make_env("libero_90", image_size=32, robot="panda")
    core = env.core_of("KITCHEN_SCENE4")
    tables, rows = env.task_tables("KITCHEN_SCENE4")
    task = jax.tree.map(lambda v: jnp.asarray(v[rows[25]]), tables)
    idx, arts = core.index, core.arts
    k = int(task.goal_slot[0])                               # the bowl's slot
    model = copy.deepcopy(core.model)
    data = mujoco.MjData(model)
    a, cabinet = 2, int(arts.owner_body[0])                  # the bottom drawer, opened 0.15 m
    data.qpos[arts.qpos[a]] = 0.15
    mujoco.mj_kinematics(model, data)
    site = data.site_xpos[idx.robot.site].copy()
    handle = data.xpos[arts.body[a]] + data.xmat[arts.body[a]].reshape(3, 3) @ arts.handle[a]
    model.body_pos[cabinet] += site + np.array([0.0, 0.02, 0.0]) - handle
    rob = idx.robot
    data.ctrl[rob.finger_act] = 0.0                          # the servos closing ...
    data.qpos[rob.finger_qpos] = (0.02, -0.02)               # ... on something 4 cm wide

    def grasp(bowl_at, close=True, taken=False):
        q = int(idx.slot_qpos[k])
        data.qpos[q:q + 3] = bowl_at
        data.qpos[q + 3:q + 7] = (1.0, 0.0, 0.0, 0.0)
        data.eq_active[:] = 0
        data.eq_active[idx.art_eq[a]] = taken
        mujoco.mj_kinematics(model, data)
        d = types.SimpleNamespace(
            qpos=jnp.asarray(data.qpos), ctrl=jnp.asarray(data.ctrl), eq_active=jnp.asarray(data.eq_active),
            xpos=jnp.asarray(data.xpos), xmat=jnp.asarray(data.xmat.reshape(-1, 3, 3)),
            site_xpos=jnp.asarray(data.site_xpos), site_xmat=jnp.asarray(data.site_xmat))
        return np.asarray(core.handle_grasp(d, task, jnp.asarray(close))).tolist()

    in_hand = site - np.array([0.0, 0.0, float(task.slot_grasp[k, 2])])   # the site at the bowl's grasp point
    far = site + np.array([0.0, -0.4, 0.0])
    bottom = [i == a for i in range(len(idx.art_eq))]
    none = [False] * len(idx.art_eq)
    assert grasp(far) == bottom                              # empty fingers closing by the bar take it
    assert grasp(in_hand) == none                            # fingers holding the bowl do not
    assert grasp(far, close=False) == none
    assert grasp(in_hand, taken=True) == bottom              # a handle already taken stays taken


@pytest.mark.parametrize("yaw", [0.0, 0.7, 2.0, -2.5])
def test_the_lean_turns_a_down_pointing_hand_about_the_world_axis_whatever_its_yaw(yaw):
    """The Euler increments of expert.lean_about equal the world-frame turn about the horizontal axis, for any
    yaw of the fingers (the rim pinch near the base took its lean from them), and the wrist moves outward."""
    from geovla_jax.sim import action_frames
    out = np.array([0.8, -0.6, 0.0])
    axis = np.array([-out[1], out[0], 0.0])
    angle = 0.1
    rot0 = np.asarray(action_frames.euler_matrix(jnp.array([np.pi, 0.0, yaw])))
    d_roll, d_pitch = expert.lean_about(jnp.asarray(axis), angle, jnp.asarray(rot0))
    leaned = np.asarray(action_frames.euler_matrix(jnp.array([np.pi + d_roll, d_pitch, yaw])))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k           # Rodrigues
    np.testing.assert_allclose(leaned, turn @ rot0, atol=3e-3)                    # first order in the angle
    assert (-leaned[:, 2]) @ out == pytest.approx(np.sin(angle), abs=1e-3)       # the wrist (above the site) out

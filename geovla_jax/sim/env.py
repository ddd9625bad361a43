"""Pure-functional batched environment over LIBERO's scenes in MJX: reset / step / observe / success.

    env = make_env("libero_goal", image_size=64)
    state = env.reset(rng, task_ids, init_ids)             # [N] worlds, all of one scene
    state = env.step(state, actions)                       # actions [N, 7] in [-1, 1]
    obs = env.observe(state)                               # image, depth, K, extrinsics, state
    ok = env.success(state)                                # bool [N]

A suite's tasks may span scenes (libero_10: 8, libero_90: 20); each scene has its own compiled model
(`Core`, shared by every Env and suite through `get_core`), and one batch of worlds is one scene
(`env.scene_batches` splits a list of episodes so). A control step is 20 Hz: the 7-D action is scaled
to <= 5 cm and <= 0.5 rad, added to the current joint positions as position-actuator targets, and
`SUBSTEPS` MJX steps run under `lax.scan`. Gripper > 0 closes: the fingers close, and if the
end-effector is within `GRASP_RADIUS` of a grasp point (a slot object's, a drawer / door handle, the
knob's lever tip) that grasp constraint switches on (see scene.py); gripper <= 0 opens and releases.
Where each world's things start at reset is sampled by initial_state.py.

`robot="panda"` swaps the hand for LIBERO's Panda (scene.py): the same action [7] in our convention is
turned into LIBERO's OSC_POSE action (action_frames.py) and run by osc.py for 25 x 2 ms substeps; slot
objects are held by finger friction, handles still by a connect when the gripper closes near one; the
state [8] is the grip site's pose in the robot's base frame (its link0), camera extrinsics are
camera -> base, and the camera is LIBERO's agentview of the scene's problem type (arenas.py).
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from geovla_jax.shared import compiling, geometry
from geovla_jax.sim import (action_frames, arenas, camera, fixtures, initial_state, layout, osc, panda, predicates,
                            scene, suites, variations)

SUBSTEPS = 5                                   # 5 x 10 ms = one 20 Hz control step
ACTION_SCALE = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5], np.float32)
ACTION_TO_JOINT = np.array([0, 1, 2, 5, 4, 3])   # joints are x, y, z, yaw, pitch, roll
WORKSPACE_LO = np.array([-0.6, -0.5, 0.0, -np.pi, -1.0, -1.0], np.float32)
WORKSPACE_HI = np.array([0.4, 0.5, 0.75, np.pi, 1.0, 1.0], np.float32)
GRASP_RADIUS = 0.03
HOME = np.array([-0.2, 0.0, 0.3], np.float32)  # above the back of the table, where LIBERO's gripper starts
HANDLE_GRIP = 0.008                            # finger opening on a handle / lever
LIT = np.array([0.95, 0.35, 0.08, 1.0], np.float32)   # a burner whose knob is on
# LIBERO's agentview camera relative to its table top: eye 0.66 m in front, 0.71 m up, pitched 39 degrees
# down (so it looks at the table 0.22 m behind the centre), 45 degree vertical field of view.
AGENTVIEW = dict(eye=(0.66, 0.0, 0.71), target=(-0.22, 0.0, 0.0), fovy_deg=45.0)
PANDA_INIT_NOISE = 0.02                        # rad, uniform per arm joint at reset (LIBERO's init states differ
                                               # from init_qpos by ~2 cm at the grip site)
CORES_KEPT = 4                                 # compiled scenes alive at once (see get_core)
_NO_BOX = ((0.0, 0.0, 0.0), (0.0, 0.0), 0.0)
_INERT = fixtures.Articulation("slide", (0, 0, 0), (1, 0, 0), (0, 0), (), (0, 0, 0), 0.0, 0.0, (0, 0))


def handle_distance(site, handles, bars, spans):
    """[A] distance from the Panda's grip site [3] to each handle's bar: to its nearest point within `spans` [A]
    either side of the handle point [A, 3] along the bar's direction [A, 3] (anywhere along a drawer's handle
    bar is within reach, not only its centre)."""
    along = jnp.clip(jnp.sum((site - handles) * bars, -1), -spans, spans)
    return jnp.linalg.norm(handles + along[:, None] * bars - site, axis=-1)


def _parts_box(art: fixtures.Articulation):
    """(centre (x, y, 0), half (x, y), top) of the box around an articulated part's colliding boxes, in its frame:
    an open drawer reaches out of its fixture's footprint, and the Panda's fingers meet its colliding boxes (its
    front and handle are visual; counting them took away every pinch of a bowl below an open drawer's front).
    None without colliding boxes (a knob)."""
    parts = [p for p in art.parts if p.collide]
    if not parts:
        return None
    pos, size = np.array([p.pos for p in parts]), np.array([p.size for p in parts])
    lo, hi = (pos - size).min(0), (pos + size).max(0)
    return ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0), tuple((hi[:2] - lo[:2]) / 2), hi[2]


@flax.struct.dataclass
class ModelFields:
    """The model fields that differ between the worlds of one scene (`Core.world_model` writes them into
    the compiled model): R = the slots' boxes then the stand, G geoms, F slots, X fixtures."""
    geom_size: jax.Array      # [R, 3] half sizes of the slots' boxes and the stand (Core.resizable geoms)
    geom_pos: jax.Array       # [R, 3] their positions in their bodies
    geom_rgba: jax.Array      # [G, 4] every geom's colour (a slot's boxes take its object's)
    body_ipos: jax.Array      # [F, 3] the slot bodies' centres of mass
    body_pos: jax.Array       # [X, 3] the fixtures' placed positions
    body_quat: jax.Array      # [X, 4] and orientations
    eq_data: jax.Array        # [neq, mjNEQDATA] constraint data (a weld's pose is written at its grasp)


@flax.struct.dataclass
class Articulations:
    """A scene's drawers, doors and knobs, each field [A] or [A, 3] (frames relative to the fixture root)."""
    pos: np.ndarray           # [A, 3] joint anchor
    axis: np.ndarray          # [A, 3] joint axis
    slide: np.ndarray         # [A] bool prismatic (a drawer), else a hinge (a door, a knob)
    handle: np.ndarray        # [A, 3] grasp point in the moving body's frame
    handle_span: np.ndarray   # [A] m either side of it, along that frame's x, the Panda may take the handle at
    lo: np.ndarray            # [A] joint range
    hi: np.ndarray            # [A]
    open_above: np.ndarray    # [A] Open / TurnOn holds above this joint value
    closed_below: np.ndarray  # [A] Close / TurnOff holds below this one
    owner_body: np.ndarray    # [A] int32 body of the fixture's root
    qpos: np.ndarray          # [A] int32 qpos address of the joint
    body: np.ndarray          # [A] int32 the moving body
    eq: np.ndarray            # [A] int32 its grasp constraint
    part_centre: np.ndarray   # [A, 3] centre of the moving body's colliding boxes' footprint (its frame, z = 0)
    part_half: np.ndarray     # [A, 2] half extents of that footprint
    part_top: np.ndarray      # [A] top of those boxes above the body's origin
    part_collides: np.ndarray  # [A] bool: it has colliding boxes (False for the inert row of a scene without parts)


@flax.struct.dataclass
class EnvState:
    """Batched over worlds [N, ...]; `scene` names the compiled model the worlds belong to."""
    data: mjx.Data
    model: ModelFields        # per-world model fields [N, ...]
    cam_to_base: jax.Array    # [N, 4, 4]
    task: layout.TaskTables   # per-world task tables [N, ...] (a row each; clear_z and goal_place set at reset)
    steps: jax.Array          # [N] int32 control steps taken
    task_id: jax.Array        # [N] int32 (index in the suite)
    init_id: jax.Array        # [N] int32
    scene: str = flax.struct.field(pytree_node=False, default="")
    controller: osc.OscState | None = None   # the Panda's OSC state [N, ...] (None with the hand)


def _quat_yaw(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


@dataclasses.dataclass(frozen=True, eq=False)
class Core:
    """One scene's compiled model and its jitted reset / step / observe / success.

    Other modules' functions jitted for a scene are cached by those modules (per_scene.cache), weakly
    keyed by the Core, so they go when get_core lets the Core go."""
    spec: scene.SceneSpec
    model: mujoco.MjModel
    mx: mjx.Model
    index: scene.SceneIndex
    cam: camera.CameraSpec
    substeps: int

    @property
    def is_panda(self) -> bool:
        return self.spec.robot == "panda"

    @functools.cached_property
    def base_from_scene(self) -> np.ndarray:
        """[4, 4] scene frame -> the observations' base frame (the Panda's link0; identity for the hand)."""
        out = np.eye(4, dtype=np.float32)
        out[:3, 3] = -np.asarray(self.spec.base_pos, np.float32)
        return out

    @functools.cached_property
    def resizable(self) -> np.ndarray:
        return np.concatenate([self.index.slot_geoms.reshape(-1), [self.index.stand_geom]]).astype(int)

    @functools.cached_property
    def arts(self) -> Articulations:
        """Per-articulation constants. A scene without articulations gets one inert row, so indexing stays
        static (no goal row ever points at it)."""
        idx = self.index
        names = idx.art_names or (None,)
        models = [fixtures.FIXTURES[dict(self.spec.fixtures)[n[0]]].articulations[n[1]] if n else None for n in names]
        f32 = np.float32

        def col(fn, dtype=f32):
            return np.array([fn(m) if m is not None else fn(_INERT) for m in models], dtype)
        fixture_names = [n for n, _ in self.spec.fixtures]
        boxes = [(_parts_box(m) if m is not None else None) or _NO_BOX for m in models]
        return Articulations(
            pos=col(lambda m: m.pos).reshape(-1, 3), axis=col(lambda m: m.axis).reshape(-1, 3),
            slide=col(lambda m: m.kind == "slide", bool), handle=col(lambda m: m.handle).reshape(-1, 3),
            handle_span=col(lambda m: m.handle_span),
            lo=col(lambda m: m.range[0]), hi=col(lambda m: m.range[1]),
            open_above=col(lambda m: m.open_above), closed_below=col(lambda m: m.closed_below),
            owner_body=np.array([idx.fixture_body[fixture_names.index(n[0])] if n else 0 for n in names], np.int32),
            qpos=np.asarray(idx.art_qpos if len(idx.art_qpos) else [0], np.int32),
            body=np.asarray(idx.art_body if len(idx.art_body) else [0], np.int32),
            eq=np.asarray(idx.art_eq if len(idx.art_eq) else [0], np.int32),
            part_centre=np.array([b[0] for b in boxes], f32), part_half=np.array([b[1] for b in boxes], f32),
            part_top=np.array([b[2] for b in boxes], f32), part_collides=np.array([b is not _NO_BOX for b in boxes]))

    # ---- per-world model ----
    def world_model(self, fields: ModelFields):
        """The model of one world (use under vmap)."""
        g, idx = self.resizable, self.index
        size = fields.geom_size
        return self.mx.replace(
            geom_size=self.mx.geom_size.at[g].set(size), geom_pos=self.mx.geom_pos.at[g].set(fields.geom_pos),
            geom_rgba=fields.geom_rgba, geom_rbound=self.mx.geom_rbound.at[g].set(jnp.linalg.norm(size, axis=-1)),
            body_ipos=self.mx.body_ipos.at[idx.slot_body].set(fields.body_ipos),
            body_pos=self.mx.body_pos.at[idx.fixture_body].set(fields.body_pos),
            body_quat=self.mx.body_quat.at[idx.fixture_body].set(fields.body_quat),
            eq_data=fields.eq_data)

    # ---- reset ----
    def _reset_world(self, key, tables, data0):
        idx, m, spec = self.index, self.model, self.spec
        X, F = len(spec.fixtures), spec.slots
        k_place, k_hand = jax.random.split(key)
        pos, yaw, q = initial_state.place(k_place, tables, self.arts)
        present = tables.ent_kind != layout.PLACE_ABSENT
        static = present.at[X:].set(present[X:] & (tables.obj_slot < 0))
        hidden = jnp.concatenate([pos[:, :2], jnp.full((pos.shape[0], 1), scene.HIDDEN_Z)], -1)
        shown = jnp.where(static[:, None], pos, hidden)
        quat = _quat_yaw(yaw)
        mocap_pos = jnp.zeros((m.nmocap, 3)).at[:, 2].set(scene.HIDDEN_Z)
        mocap_quat = jnp.zeros((m.nmocap, 4)).at[:, 0].set(1.0)
        mocap_pos = mocap_pos.at[idx.object_mocap].set(shown[X:])
        mocap_quat = mocap_quat.at[idx.object_mocap].set(quat[X:])
        stand = tables.stand_obj
        stand_xy = pos[X + jnp.maximum(stand, 0), :2]
        stand_pos = jnp.concatenate([stand_xy, jnp.where(stand >= 0, tables.stand_half[2], scene.HIDDEN_Z)[None]])
        mocap_pos = mocap_pos.at[idx.stand_mocap].set(stand_pos)

        qpos = jnp.asarray(m.qpos0, jnp.float32)
        if self.is_panda:
            rob = idx.robot
            noise = jax.random.uniform(k_hand, (7,), minval=-PANDA_INIT_NOISE, maxval=PANDA_INIT_NOISE)
            qpos = qpos.at[rob.arm_qpos].set(jnp.asarray(panda.INIT_QPOS, jnp.float32) + noise)
            qpos = qpos.at[rob.finger_qpos].set(jnp.asarray(panda.FINGER_INIT, jnp.float32))
        else:
            hand = jnp.asarray(HOME) + jax.random.uniform(k_hand, (3,), minval=-0.02, maxval=0.02)
            qpos = qpos.at[idx.arm_qpos].set(jnp.concatenate([hand, jnp.zeros(3)]))
            qpos = qpos.at[idx.finger_qpos].set(scene.FINGER_OPEN)
        for k in range(F):
            o = tables.slot_obj[k]
            park = jnp.array([2.0 + 0.3 * k, 0.0, 1e-3])
            p = jnp.where(o >= 0, pos[X + jnp.maximum(o, 0)] + jnp.array([0, 0, 1e-4]), park)
            a = idx.slot_qpos[k]
            qpos = qpos.at[a:a + 3].set(p).at[a + 3:a + 7].set(_quat_yaw(yaw[X + jnp.maximum(o, 0)]))
        if len(idx.art_qpos):
            qpos = qpos.at[idx.art_qpos].set(q)

        fields = ModelFields(
            geom_size=jnp.concatenate([tables.slot_size.reshape(-1, 3), tables.stand_half[None]], 0),
            geom_pos=jnp.concatenate([tables.slot_pos.reshape(-1, 3), jnp.zeros((1, 3))], 0),
            geom_rgba=jnp.asarray(m.geom_rgba).at[idx.slot_geoms.reshape(-1)].set(tables.slot_rgba.reshape(-1, 4)),
            body_ipos=tables.slot_ipos, body_pos=shown[:X], body_quat=quat[:X],
            eq_data=jnp.asarray(m.eq_data, jnp.float32))
        mw = self.world_model(fields)
        if self.is_panda:
            ctrl = jnp.zeros(m.nu, jnp.float32)
        else:
            ctrl = jnp.concatenate([qpos[idx.arm_qpos], jnp.full(2, scene.FINGER_OPEN)])
        data = data0.replace(qpos=qpos, ctrl=ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        data = mjx.kinematics(mw, data)   # poses for observe/success; the first step runs the rest
        tops = jnp.where(static, pos[:, 2] + tables.ent_height, 0.0)
        goal_place = initial_state.table_places(tables, pos, yaw, static, X)
        task = tables.replace(clear_z=jnp.max(tops), goal_place=goal_place)
        ctl = osc.init_state(mw, data, idx.robot) if self.is_panda else None
        return data, fields, self.cam.extrinsics(tables.cam_yaw), task, ctl

    @functools.cached_property
    def reset_fn(self):
        def reset(keys, tables, task_ids, init_ids):
            data0 = mjx.make_data(self.mx)        # world-independent: made once, not per world
            data, fields, cam, task, ctl = jax.vmap(self._reset_world, in_axes=(0, 0, None))(keys, tables, data0)
            return EnvState(data=data, model=fields, cam_to_base=cam, task=task,
                            steps=jnp.zeros(keys.shape[0], jnp.int32), task_id=task_ids, init_id=init_ids,
                            scene=self.spec.name, controller=ctl)
        return compiling.jit(reset)

    # ---- step ----
    def handle_points(self, data):
        """World positions [A, 3] of the articulations' grasp points (drawer / door handles, the knob's tip)."""
        ab = self.index.art_body
        return data.xpos[ab] + jnp.einsum("kij,kj->ki", data.xmat[ab], jnp.asarray(self.arts.handle))

    def grasp_points(self, data, task):
        """World grasp points [F + A, 3] (slot objects, then handles) and which are live [F + A]."""
        sb = self.index.slot_body
        slots = data.xpos[sb] + jnp.einsum("kij,kj->ki", data.xmat[sb], task.slot_grasp)
        live = jnp.concatenate([task.slot_obj >= 0, jnp.ones(len(self.index.art_body), bool)])
        return jnp.concatenate([slots, self.handle_points(data)], 0), live

    def grip_site(self, data):
        """The grasping point's world position [3] and rotation [3, 3]: the hand's origin (its joints'
        frame) or the Panda's grip site."""
        if self.is_panda:
            return osc.site_pose(data, self.index.robot)
        return data.xpos[self.index.hand_body], data.xmat[self.index.hand_body]

    def handle_grasp(self, data, task, close):
        """[A] which handle's connect is on after this control step (the Panda): one taken stays on while the
        gripper is closed; else the nearest within GRASP_RADIUS of the grip site (of a drawer's bar) switches
        on as it closes, unless the fingers hold an object (lifting a bowl beside an open drawer, the closed
        fingers passed within reach of its bar, and the drawer held the bowl down)."""
        idx = self.index
        site_pos, _ = self.grip_site(data)
        dist = handle_distance(site_pos, self.handle_points(data), data.xmat[idx.art_body][:, :, 0],
                               self.arts.handle_span)
        active = data.eq_active[idx.art_eq]
        nearest = jnp.argmin(dist)
        holding = predicates.held(data, idx, task).any()
        take = jax.nn.one_hot(nearest, len(idx.art_body), dtype=bool) & (dist[nearest] < GRASP_RADIUS) & ~holding
        return jnp.where(active.any(), active, take) & close

    def _step_panda(self, data, fields, task, ctl, action):
        """One control step of the Panda: a handle grasp switched on or off, then OSC_POSE's substeps."""
        idx = self.index
        a = jnp.clip(action, -1.0, 1.0)
        site_pos, site_rot = self.grip_site(data)
        close = a[6] > 0
        if len(idx.art_eq):
            handles = self.handle_points(data)
            active = data.eq_active[idx.art_eq]
            new = self.handle_grasp(data, task, close)
            # The connect holds the handle where it is relative to the gripper when it switches on (the
            # site closes a little in front of it): write that anchor now, so nothing jumps.
            g = idx.hand_body
            anchor = jnp.einsum("ji,kj->ki", data.xmat[g], handles - data.xpos[g])        # [A, 3] gripper frame
            rows = fields.eq_data[idx.art_eq]
            rows = jnp.where((new & ~active)[:, None], rows.at[:, 0:3].set(anchor), rows)
            fields = fields.replace(eq_data=fields.eq_data.at[idx.art_eq].set(rows))
            data = data.replace(eq_active=data.eq_active.at[idx.art_eq].set(new))
        mw = self.world_model(fields)
        cfg = osc.OscConfig(substeps=self.substeps)
        data, ctl = osc.control_step(mw, data, ctl, action_frames.libero_action(a, site_rot), idx=idx.robot, cfg=cfg)
        return data, fields, ctl

    def _step_world(self, data, fields, task, action):
        idx = self.index
        a = jnp.clip(action, -1.0, 1.0)
        delta = (a[:6] * ACTION_SCALE)[ACTION_TO_JOINT]       # (droll, dpitch, dyaw) -> joint order
        arm = jnp.clip(data.qpos[idx.arm_qpos] + delta, WORKSPACE_LO, WORKSPACE_HI)
        close = a[6] > 0
        points, live = self.grasp_points(data, task)
        ee = data.qpos[idx.arm_qpos[:3]]
        dist = jnp.where(live, jnp.linalg.norm(points - ee, axis=-1), jnp.inf)
        nearest = jnp.argmin(dist)
        eqs = np.concatenate([idx.slot_eq, idx.art_eq]).astype(int)
        active = data.eq_active[eqs]
        n = len(eqs)
        new = jnp.where(active.any(), active, jax.nn.one_hot(nearest, n, dtype=bool) & (dist[nearest] < GRASP_RADIUS))
        new = new & close
        # A weld grasp keeps the object where it is relative to the hand (no jump): write that pose now.
        hand_pos, hand_quat = data.xpos[idx.hand_body], data.xquat[idx.hand_body]
        hand_inv = hand_quat * jnp.array([1.0, -1.0, -1.0, -1.0])
        sb = idx.slot_body
        rel_pos = jnp.einsum("ji,kj->ki", data.xmat[idx.hand_body], data.xpos[sb] - hand_pos)
        rel_quat = jax.vmap(lambda q: _quat_mul(hand_inv, q))(data.xquat[sb])
        rows = jnp.concatenate([jnp.zeros((len(sb), 3)), rel_pos, rel_quat, jnp.ones((len(sb), 1))], -1)
        rows = jnp.pad(rows, ((0, 0), (0, fields.eq_data.shape[-1] - rows.shape[-1])))   # mjNEQDATA may exceed 11
        newly = new[:len(sb)] & ~active[:len(sb)]
        eq_data = fields.eq_data
        eq_data = eq_data.at[idx.slot_eq].set(jnp.where(newly[:, None], rows, eq_data[idx.slot_eq]))
        fields = fields.replace(eq_data=eq_data)
        widths = jnp.concatenate([task.slot_grip, jnp.full(len(idx.art_eq), HANDLE_GRIP)])
        finger = jnp.where(close, jnp.sum(jnp.where(new, widths, 0.0)), scene.FINGER_OPEN)
        data = data.replace(ctrl=jnp.concatenate([arm, jnp.stack([finger, finger])]),
                            eq_active=data.eq_active.at[eqs].set(new))
        mw = self.world_model(fields)

        def substep(d, _):
            return mjx.step(mw, d), None
        data, _ = jax.lax.scan(substep, data, None, length=self.substeps)
        return data, fields

    @functools.cached_property
    def step_fn(self):
        def step(state: EnvState, action):
            if self.is_panda:
                data, fields, ctl = jax.vmap(self._step_panda)(state.data, state.model, state.task, state.controller, action)
                return state.replace(data=data, model=fields, steps=state.steps + 1, controller=ctl)
            data, fields = jax.vmap(self._step_world)(state.data, state.model, state.task, action)
            return state.replace(data=data, model=fields, steps=state.steps + 1)
        return compiling.jit(step)

    def mujoco_copy(self, state: EnvState, w: int):
        """World w of a state as CPU MuJoCo (MjModel with its per-world fields, MjData with its state)."""
        m = scene.load_model(self.spec)
        m.opt.jacobian = self.model.opt.jacobian
        f = jax.tree.map(lambda x: np.asarray(x[w]), state.model)
        g, idx = self.resizable, self.index
        m.geom_size[g], m.geom_pos[g], m.geom_rgba[:] = f.geom_size, f.geom_pos, f.geom_rgba
        m.geom_rbound[g] = np.linalg.norm(f.geom_size, axis=-1)
        m.body_ipos[idx.slot_body] = f.body_ipos
        m.body_pos[idx.fixture_body], m.body_quat[idx.fixture_body] = f.body_pos, f.body_quat
        m.eq_data[:] = f.eq_data
        d = mujoco.MjData(m)
        for name in ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "eq_active"):
            getattr(d, name)[:] = np.asarray(getattr(state.data, name)[w])
        mujoco.mj_forward(m, d)
        return m, d

    # ---- observation / success ----
    def ee_state(self, data):
        """[N, 8] = x, y, z, roll, pitch, yaw, finger_left, finger_right (base frame; openings >= 0)."""
        q = data.qpos
        if self.is_panda:
            rob = self.index.robot
            pos = data.site_xpos[:, rob.site] - jnp.asarray(self.spec.base_pos, jnp.float32)   # [N, 3]
            rpy = jax.vmap(action_frames.euler_xyz)(data.site_xmat[:, rob.site].reshape(-1, 3, 3))
            fingers = q[..., rob.finger_qpos] * jnp.array([1.0, -1.0])
            return jnp.concatenate([pos, rpy, fingers], -1).astype(jnp.float32)
        i = self.index.arm_qpos
        return jnp.concatenate([q[..., i[:3]], q[..., i[5:6]], q[..., i[4:5]], q[..., i[3:4]],
                                q[..., self.index.finger_qpos]], -1).astype(jnp.float32)

    def lit_rgba(self, data, rgba):
        """Colours with every burner whose knob is on drawn lit (LIBERO shows a lit burner)."""
        idx = self.index
        if not len(idx.burner_geom):
            return rgba
        on = data.qpos[idx.art_qpos[idx.burner_art]] > self.arts.open_above[idx.burner_art]
        return rgba.at[idx.burner_geom].set(jnp.where(on[:, None], jnp.asarray(LIT), rgba[idx.burner_geom]))

    @functools.cached_property
    def observe_fn(self):
        K = self.cam.intrinsics()
        h, w = self.cam.height, self.cam.width

        def observe(state: EnvState):
            # All worlds in one call: the caster chunks them itself (bounded memory at any batch size).
            fields = state.model
            geom_size = jax.vmap(lambda s: self.mx.geom_size.at[self.resizable].set(s))(fields.geom_size)
            rgba = jax.vmap(self.lit_rgba)(state.data, fields.geom_rgba)
            image, depth = camera.render_batch(self.mx, state.data, K, state.cam_to_base, h, w,
                                               geom_size=geom_size, geom_rgba=rgba)
            n = image.shape[0]
            return dict(image=image, depth=depth, camera_intrinsics=jnp.broadcast_to(K, (n, 3, 3)),
                        camera_extrinsics=jnp.asarray(self.base_from_scene) @ state.cam_to_base,
                        state=self.ee_state(state.data))
        return compiling.jit(observe)

    @functools.cached_property
    def wrist_observe_fn(self):
        """The Panda's eye-in-hand camera (LIBERO's robot0_eye_in_hand: on the flange, fovy 75), as
        wrist_image, wrist_depth, wrist_camera_intrinsics, wrist_camera_extrinsics (camera -> base), the
        LIBERO bridge's field names."""
        if not self.is_panda:
            raise ValueError(f"scene {self.spec.name}: the eye-in-hand camera needs robot='panda'")
        arena = scene_arena(self.spec)
        h, w = self.cam.height, self.cam.width
        K = geometry.intrinsics_from_fov(w, h, arena.wrist_fovy)
        flange = self.index.body[panda.PREFIX + "right_hand"]
        fingers = ("leftfinger", "rightfinger", "leftpad", "rightpad")
        hidden = np.array([g for name, g in self.index.geom.items() if name and name.startswith(panda.PREFIX)
                           and not name[len(panda.PREFIX):].startswith(fingers)], int)
        mount = np.eye(4, dtype=np.float32)
        q = arena.wrist_quat
        mount[:3, :3] = np.asarray(mujoco_quat_mat(q)) @ np.diag([1.0, -1.0, -1.0])   # MuJoCo -> OpenCV axes
        mount[:3, 3] = arena.wrist_pos

        def observe(state: EnvState):
            d, fields = state.data, state.model
            body = jnp.zeros((d.xpos.shape[0], 4, 4), jnp.float32).at[:, 3, 3].set(1.0)
            body = body.at[:, :3, :3].set(d.xmat[:, flange]).at[:, :3, 3].set(d.xpos[:, flange])
            cams = body @ jnp.asarray(mount)
            geom_size = jax.vmap(lambda s: self.mx.geom_size.at[self.resizable].set(s))(fields.geom_size)
            rgba = jax.vmap(self.lit_rgba)(d, fields.geom_rgba)
            # The camera sits inside our wrist capsule and just outside our hand box (primitives around
            # robosuite's narrower meshes), so it sees only the fingers of the robot: the rest is not drawn.
            rgba = rgba.at[:, hidden, 3].set(0.0)
            image, depth = camera.render_batch(self.mx, d, K, cams, h, w, geom_size=geom_size, geom_rgba=rgba)
            n = image.shape[0]
            return dict(wrist_image=image, wrist_depth=depth, wrist_camera_intrinsics=jnp.broadcast_to(K, (n, 3, 3)),
                        wrist_camera_extrinsics=jnp.asarray(self.base_from_scene) @ cams)
        return compiling.jit(observe)

    @functools.cached_property
    def success_fn(self):
        def one(data, task):
            return predicates.all_goals_hold(task, data, self.index, self.arts)
        return compiling.jit(lambda s: jax.vmap(one)(s.data, s.task))


def default_substeps(robot: str) -> int:
    return osc.SUBSTEPS if robot == "panda" else SUBSTEPS


def mujoco_quat_mat(quat) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


def scene_arena(spec: scene.SceneSpec) -> arenas.Arena:
    """LIBERO's base and cameras for the scene's problem type."""
    return arenas.arena_of({t.record.get("problem", "") for t in suites.scenes()[spec.name]}.pop())


def agentview(spec: scene.SceneSpec) -> dict:
    """The third-person camera of a scene: LIBERO's agentview of its problem type for the Panda (arenas.py);
    the kitchen's for every hand scene."""
    if spec.robot != "panda":
        return AGENTVIEW
    a = scene_arena(spec)
    return dict(eye=a.agentview_pos, target=a.agentview_target, fovy_deg=a.agentview_fovy)


@functools.lru_cache(maxsize=CORES_KEPT)
def get_core(scene_name: str, image_size: int = 224, substeps: int | None = None, robot: str = "hand") -> Core:
    """Shared per (scene, image size, substeps): every Env of that scene reuses the compiled functions.

    Only the CORES_KEPT most recently used stay alive: one compiled scene holds ~6,000 memory maps of
    XLA's CPU code, and Linux allows 65,530 per process (vm.max_map_count), so a process walking
    libero_90's 20 scenes would fail ("LLVM ... Cannot allocate memory") if it kept them all. Callers
    go scene by scene (`Env.scene_batches`), so an evicted scene is rarely needed again.
    """
    spec = layout.scene_spec(scene_name, robot=robot)
    model = scene.load_model(spec)
    # Sparse mass matrix on CPU: two batched LAPACK Cholesky kernels running concurrently deadlock XLA's
    # small CPU thread pool once the batch is large (seen at 100 worlds on 2 cores); accelerators keep dense.
    model.opt.jacobian = (mujoco.mjtJacobian.mjJAC_SPARSE if jax.default_backend() == "cpu"
                          else mujoco.mjtJacobian.mjJAC_DENSE)
    cam = camera.CameraSpec(height=image_size, width=image_size, **agentview(spec))
    return Core(spec=spec, model=model, mx=mjx.put_model(model), index=scene.scene_index(model, spec),
                cam=cam, substeps=substeps or default_substeps(robot))


class Env:
    """One suite over its scenes' cores; tasks and initial states are chosen per world at reset."""

    def __init__(self, suite: str, image_size: int = 224, substeps: int | None = None, robot: str = "hand",
                 wrist_camera: bool = False):
        if robot not in scene.ROBOTS:
            raise ValueError(f"Env robot must be one of {scene.ROBOTS}, got {robot!r}")
        if wrist_camera and robot != "panda":
            raise ValueError("Env wrist_camera=True needs robot='panda' (the hand has no eye-in-hand camera)")
        self.wrist_camera = wrist_camera
        self.suite = suite
        self.tasks = suites.get_suite(suite)
        self.robot = robot
        self.image_size, self.substeps = image_size, substeps or default_substeps(robot)
        self.scenes = tuple(dict.fromkeys(t.scene for t in self.tasks))
        self._tables = {}

    def core_of(self, scene_name: str) -> Core:
        return get_core(scene_name, self.image_size, self.substeps, self.robot)

    @property
    def core(self) -> Core:
        """The core of a one-scene suite (libero_spatial / object / goal)."""
        if len(self.scenes) != 1:
            raise ValueError(f"{self.suite} spans {len(self.scenes)} scenes; use env.core_of(state.scene)")
        return self.core_of(self.scenes[0])

    def scene_of(self, task_ids) -> str:
        names = {self.tasks[int(t)].scene for t in np.asarray(task_ids).reshape(-1)}
        if len(names) != 1:
            raise ValueError(f"{self.suite}: one batch of worlds must be one scene, task_ids span {sorted(names)} "
                             "(split episodes with env.scene_batches)")
        return names.pop()

    def scene_batches(self, pairs, batch_size: int):
        """Split (task, init) pairs into batches of at most `batch_size` pairs of one scene each.

        Yields lists of indices into `pairs`, scene by scene in order of first appearance.
        """
        by_scene: dict = {}
        for i, (t, _) in enumerate(pairs):
            by_scene.setdefault(self.tasks[int(t)].scene, []).append(i)
        for ids in by_scene.values():
            for start in range(0, len(ids), batch_size):
                yield ids[start:start + batch_size]

    def max_steps(self, suite: str | None = None) -> int:
        return suites.MAX_STEPS[suite or self.suite]

    def instructions(self, task_ids) -> list[str]:
        return [self.tasks[int(t)].instruction for t in np.asarray(task_ids)]

    def task_tables(self, scene_name: str, variation=None) -> tuple[layout.TaskTables, dict]:
        """(task tables of this suite's tasks in `scene_name`, {suite task id: row})."""
        key = (scene_name, variations.key(variation))
        if key not in self._tables:
            ids = [i for i, t in enumerate(self.tasks) if t.scene == scene_name]
            tasks = [self.tasks[i] for i in ids]
            core = self.core_of(scene_name)
            tables = layout.task_tables(core.spec, core.index, tasks)
            if variation is not None:
                variations.apply(tables, tasks, core.spec, variation)
            self._tables[key] = (tables, {t: r for r, t in enumerate(ids)})
        return self._tables[key]

    def reset(self, rng, task_ids, init_ids, variation=None) -> EnvState:
        """Worlds for (task, init) pairs of one scene; init_id in [0, 50) is a fixed seeded state, < 0 draws
        from rng."""
        task_ids = np.asarray(task_ids, np.int32)
        init_ids = np.asarray(init_ids, np.int32)
        if task_ids.shape != init_ids.shape or task_ids.ndim != 1:
            raise ValueError(f"reset: task_ids {task_ids.shape} and init_ids {init_ids.shape} must be equal 1-D")
        if task_ids.min() < 0 or task_ids.max() >= len(self.tasks):
            raise ValueError(f"reset: task_ids must be in [0, {len(self.tasks)}) for {self.suite}, got {task_ids}")
        if init_ids.max() >= suites.NUM_INITS:
            raise ValueError(f"reset: init_ids must be < {suites.NUM_INITS}, got {init_ids}")
        name = self.scene_of(task_ids)
        variations.require([self.tasks[int(t)] for t in dict.fromkeys(task_ids.tolist())], variation)
        tables, row = self.task_tables(name, variation)
        base = jax.random.PRNGKey(suites.suite_seed(self.suite))
        fresh = jax.random.split(rng, len(task_ids))
        keys = jnp.stack([fresh[k] if i < 0 else jax.random.fold_in(jax.random.fold_in(base, int(t)), int(i))
                          for k, (t, i) in enumerate(zip(task_ids, init_ids))])
        rows = np.array([row[int(t)] for t in task_ids])
        world_tables = jax.tree.map(lambda v: jnp.asarray(v[rows]), tables)
        return self.core_of(name).reset_fn(keys, world_tables, jnp.asarray(task_ids), jnp.asarray(init_ids))

    def step(self, state: EnvState, action) -> EnvState:
        return self.core_of(state.scene).step_fn(state, jnp.asarray(action, jnp.float32))

    def observe(self, state: EnvState) -> dict:
        core = self.core_of(state.scene)
        obs = core.observe_fn(state)
        if self.wrist_camera:
            obs.update(core.wrist_observe_fn(state))
        return obs

    def success(self, state: EnvState):
        return self.core_of(state.scene).success_fn(state)


def make_env(suite: str, image_size: int = 224, substeps: int | None = None, robot: str = "hand",
             wrist_camera: bool = False) -> Env:
    return Env(suite, image_size, substeps, robot, wrist_camera)

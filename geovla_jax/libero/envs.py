"""A LIBERO task or one of robosuite's own tasks behind one interface, observed in our layout (runs in
LIBERO's venv: numpy, robosuite, LIBERO).

    env = BridgeEnv(EnvSpec(suite="libero_goal", task_id=3, image_size=128))   # LIBERO's assets
    env = BridgeEnv(EnvSpec(robosuite_task="Lift", image_size=32))              # assets in robosuite's wheel
    frame = env.reset_to(env.init_states()[0])     # our fields (frames.py), images upright
    frame, success = env.step(libero_action)       # LIBERO's OSC_POSE action [7]

Cameras are rendered here, after `sim.forward()`, rather than by robosuite's camera observables: robosuite
renders at the kinematics of the last substep's start, while its controller acts from the forwarded pose;
forwarding first puts the images, camera poses and state at the pose the next action is applied to (and
changes no physics: MuJoCo steps forward from the same qpos / qvel). LIBERO's envs keep their own
settings (OSC_POSE, 20 Hz, hard reset); robosuite tasks get LIBERO's controller, rate and noise-free
arm reset.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from geovla_jax.libero import frames

CAMERAS = {"agentview": "", "robot0_eye_in_hand": "wrist_"}   # robosuite camera -> prefix of our field names
ROBOSUITE_INSTRUCTIONS = {"Lift": "lift the red cube", "Stack": "stack the red cube on the green cube",
                          "Door": "open the door"}


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Which env: a LIBERO suite's task (suite, task_id) or a robosuite task by name (robosuite_task)."""
    suite: str = ""
    task_id: int = 0
    robosuite_task: str = ""
    image_size: int = 128
    cameras: tuple = ("agentview", "robot0_eye_in_hand")
    msaa: bool = False          # LIBERO renders with 4x multisampling; see BridgeEnv.observe for why not here

    def __post_init__(self):
        if bool(self.suite) == bool(self.robosuite_task):
            raise ValueError(f"EnvSpec: give exactly one of suite (LIBERO) or robosuite_task, got {self}")
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"EnvSpec.cameras: {unknown or 'none'}; known cameras: {sorted(CAMERAS)}")
        if self.image_size < 8:
            raise ValueError(f"EnvSpec.image_size must be >= 8 pixels, got {self.image_size}")

    @property
    def label(self) -> str:
        return f"{self.suite}/{self.task_id}" if self.suite else f"robosuite/{self.robosuite_task}"


def libero_task(suite: str, task_id: int):
    """(LIBERO's benchmark object of `suite`, its task `task_id`), with errors that name what exists."""
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; LIBERO has {sorted(suites)}")
    bench = suites[suite]()
    if not 0 <= task_id < bench.n_tasks:
        raise ValueError(f"{suite} has tasks 0..{bench.n_tasks - 1}, got task {task_id}")
    return bench, bench.get_task(task_id)


def localize_model_xml(xml: str) -> str:
    """A recorded model's mesh / texture files, found under this machine's robosuite and LIBERO assets:
    a path that does not exist here is cut after its last `robosuite` component (-> robosuite's package
    dir) or its last `assets` component (-> LIBERO's assets dir)."""
    import xml.etree.ElementTree as ET

    import robosuite

    roots = {"robosuite": os.path.dirname(robosuite.__file__)}
    try:
        from libero.libero import get_libero_path

        roots["assets"] = get_libero_path("assets")
    except ImportError:
        pass
    tree = ET.fromstring(xml)
    for elem in tree.iter():
        path = elem.get("file")
        if elem.tag not in ("mesh", "texture", "hfield", "skin") or not path or os.path.exists(path):
            continue
        parts = path.split("/")
        for anchor, root in roots.items():
            if anchor in parts:
                cut = len(parts) - 1 - parts[::-1].index(anchor)
                elem.set("file", os.path.join(root, *parts[cut + 1:]))
                break
    return ET.tostring(tree, encoding="unicode")


def instruction_of(spec: EnvSpec) -> str:
    """The task's instruction: LIBERO's (from its benchmark), or ours for a robosuite task."""
    if spec.suite:
        return libero_task(spec.suite, spec.task_id)[1].language
    if spec.robosuite_task not in ROBOSUITE_INSTRUCTIONS:
        raise ValueError(f"robosuite task {spec.robosuite_task!r} has no instruction here; known: "
                         f"{sorted(ROBOSUITE_INSTRUCTIONS)}")
    return ROBOSUITE_INSTRUCTIONS[spec.robosuite_task]


class BridgeEnv:
    """One env process's env. `frame` dicts hold per camera (prefix '' for agentview, 'wrist_' for the
    eye-in-hand camera) image uint8 [H, W, 3] upright, depth float32 [H, W] metres, camera_intrinsics
    [3, 3], camera_extrinsics [4, 4] (camera -> base, OpenCV axes); state float32 [8]; and ee_rot_base
    [3, 3] and base_rot [3, 3], what frames.libero_action / our_action take."""

    def __init__(self, spec: EnvSpec):
        self.spec = spec
        self.instruction = instruction_of(spec)
        size = spec.image_size
        if spec.suite:
            from libero.libero import get_libero_path
            from libero.libero.envs import OffScreenRenderEnv

            self._bench, task = libero_task(spec.suite, spec.task_id)
            bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
            self._env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size,
                                           use_camera_obs=False)
            self._suite_env = self._env.env
        else:
            import robosuite

            instruction_of(spec)      # an unknown task fails here, naming the known ones
            self._env = robosuite.make(
                spec.robosuite_task, robots="Panda", has_renderer=False, has_offscreen_renderer=True,
                use_camera_obs=False, ignore_done=True, hard_reset=False, control_freq=20, horizon=100_000,
                initialization_noise=None,      # LIBERO's: the arm resets to init_qpos, which OSC's nullspace
                                                # term pulls toward, so a replay's torques match the recording's
                controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"))
            self._suite_env = self._env

    # ------------------------------------------------------------ raw MuJoCo
    # Properties, not attributes: LIBERO's hard reset builds a new sim (and robot bindings) every reset.
    @property
    def sim(self):
        return self._suite_env.sim

    @property
    def robot(self):
        return self._suite_env.robots[0]

    @property
    def model(self):
        return self.sim.model._model

    @property
    def data(self):
        return self.sim.data._data

    def flat_state(self) -> np.ndarray:
        """[1 + nq + nv] = time, qpos, qvel: the layout of LIBERO's `states` and init files."""
        return np.asarray(self.sim.get_state().flatten(), np.float64)

    def base_pose(self):
        """(position [3], rotation [3, 3] = R_world<-base) of the robot's root body."""
        body = self.model.body(self.robot.robot_model.root_body).id
        return np.array(self.data.xpos[body]), np.array(self.data.xmat[body]).reshape(3, 3)

    # ------------------------------------------------------------ episodes
    def init_states(self, count: int = 50) -> np.ndarray:
        """LIBERO: the task's fixed initial states (its init file). robosuite: the state after a reset
        with np.random seeded k, k < count (robosuite places objects with numpy's global RNG)."""
        if self.spec.suite:
            return np.asarray(self._bench.get_task_init_states(self.spec.task_id), np.float64)[:count]
        return self.sampled_states(count, seed=0)

    def sampled_states(self, count: int, seed: int = 0) -> np.ndarray:
        """States of `count` resets with np.random seeded seed + k: a robosuite task's objects (and a LIBERO
        task's, from its BDDL regions, as LIBERO's own demonstrations began) placed at random."""
        states = []
        for k in range(count):
            np.random.seed(seed + k)
            self._env.reset()
            states.append(self.flat_state())
        return np.stack(states)

    def proprio(self) -> dict:
        """robosuite's proprioception as LIBERO's HDF5 layout stores it (world frame; eef_quat xyzw of the
        hand body, as robosuite's `robot0_eef_quat` observation)."""
        d, robot = self.data, self.robot
        hand = self.model.body(robot.robot_model.eef_name).id
        w, x, y, z = np.array(d.xquat[hand])
        return {"joint_pos": np.array([d.qpos[i] for i in robot._ref_joint_pos_indexes]),
                "gripper_qpos": np.array([d.qpos[i] for i in robot._ref_gripper_joint_pos_indexes]),
                "eef_pos": np.array(d.site_xpos[robot.eef_site_id]), "eef_quat": np.array([x, y, z, w]),
                "eef_rot": np.array(d.xmat[hand]).reshape(3, 3)}

    def reset_to(self, state, render: bool = True, model_xml: str = "") -> dict:
        """Reset, then put the sim in `state` (LIBERO: `set_init_state`, as its evaluation does).

        model_xml (a demonstration's `model_file`): the model is rebuilt from it first, as LIBERO's
        create_dataset.py does, because a model build draws what the flat state does not hold: LIBERO
        places its fixtures (cabinet, stove: bodies without joints) anew at every hard reset, robosuite
        draws Lift's cube size. Asset paths of the recording machine are mapped to this one's
        (`localize_model_xml`). Without it (evaluation) the env resets as LIBERO's evaluation does."""
        state = np.asarray(state, np.float64)
        if model_xml:
            self._env.reset_from_xml_string(localize_model_xml(model_xml))
        else:
            self._env.reset()
        expected = 1 + self.model.nq + self.model.nv
        if state.shape != (expected,):
            raise ValueError(f"{self.spec.label}: a flat state is [1 + nq + nv] = [{expected}], got {state.shape}")
        if self.spec.suite:
            self._env.set_init_state(state)
        else:
            self.sim.set_state_from_flattened(state)
            self.sim.forward()
        # What MuJoCo's flat state does not hold, put where a replay of this state finds it again: the
        # controller's goal (a zero rotation delta keeps the old goal_ori, so the reset's random pose
        # would pull at the arm) at the current pose, and the finger command ramp at rest (it outlives
        # a soft reset).
        controller = self.robot.controller
        controller.update(force=True)
        controller.reset_goal()
        self.robot.gripper.current_action = np.zeros(self.robot.gripper.dof)
        return self.observe(render)

    def step(self, libero_action, render: bool = True) -> tuple[dict, bool]:
        """One 20 Hz control step of LIBERO's OSC_POSE action [7]; (frame after it, task success)."""
        action = np.asarray(libero_action, np.float64)
        if action.shape != (7,):
            raise ValueError(f"{self.spec.label}: LIBERO's action is [7], got {action.shape}")
        self._env.step(action)
        return self.observe(render), self.success()

    def success(self) -> bool:
        return bool(self._suite_env._check_success())

    # ------------------------------------------------------------ observation
    def observe(self, render: bool = True) -> dict:
        """Our fields at the current (forwarded) pose: see the class docstring (render=False: the state
        fields only, no camera)."""
        self.sim.forward()
        m, d = self.model, self.data
        base_pos, base_rot = self.base_pose()
        site = self.robot.eef_site_id
        site_pos, site_rot = np.array(d.site_xpos[site]), np.array(d.site_xmat[site]).reshape(3, 3)
        fingers = np.array([d.qpos[i] for i in self.robot._ref_gripper_joint_pos_indexes])
        out = {"state": frames.ee_state(base_pos, base_rot, site_pos, site_rot, fingers),
               "ee_rot_base": frames.pose_in_base(base_pos, base_rot, site_pos, site_rot)[1],
               "base_rot": base_rot}
        if not render:
            return out
        self._set_multisampling()
        size = self.spec.image_size
        extent, znear, zfar = m.stat.extent, m.vis.map.znear, m.vis.map.zfar
        for cam in self.spec.cameras:
            prefix, cid = CAMERAS[cam], m.camera(cam).id
            # sim.render reads OpenGL's buffer, bottom row first, whatever robosuite.macros.IMAGE_CONVENTION says
            rgb, zbuf = self.sim.render(width=size, height=size, camera_name=cam, depth=True)
            out[prefix + "image"] = frames.upright(rgb, "opengl")
            out[prefix + "depth"] = frames.depth_metres(frames.upright(zbuf, "opengl", row_axis=-2), znear, zfar, extent)
            out[prefix + "camera_intrinsics"] = frames.camera_intrinsics(float(m.cam_fovy[cid]), size, size)
            out[prefix + "camera_extrinsics"] = frames.camera_extrinsics(
                np.array(d.cam_xpos[cid]), np.array(d.cam_xmat[cid]).reshape(3, 3), base_pos, base_rot)
        return out

    def _set_multisampling(self):
        """Render without multisampling unless spec.msaa: with it (LIBERO's and robosuite's default, 4
        samples) MuJoCo 2.3.7 reads back the depth of one sub-pixel sample, measured here up to 2 cm off
        the ray through the pixel centre at 64 px (median 3 mm on Lift's table); without it depth matches
        MuJoCo's ray caster to micrometres. RGB loses antialiasing. The context is rebuilt once per sim
        (LIBERO's hard reset makes a new one every episode)."""
        want = 4 if self.spec.msaa else 0
        model, ctx = self.model, self.sim._render_context_offscreen
        if model.vis.quality.offsamples != want or ctx.con.offSamples != want:
            model.vis.quality.offsamples = want
            ctx.gl_ctx.make_current()
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()

    def close(self):
        self._env.close()

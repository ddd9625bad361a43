"""geovla_jax/libero/frames.py, the one mapping between LIBERO's embodiment and ours, in numpy: each direction
of the action map against the goal pose the other convention defines, the rotation helpers against the
policy's own `transforms.rotation_matrix`, and the LIBERO-side modules' import graph (numpy only).

The same maps against a running robosuite controller and renderer: tests/test_libero_bridge.py.
"""

import ast
import pathlib

import numpy as np
import pytest

from geovla_jax.libero import frames

RNG = np.random.default_rng(0)
DOWN = np.diag([1.0, -1.0, -1.0])          # LIBERO's grip site pointing down: roll = pi


def _random_rotations(n, spread=0.6):
    """Rotations around LIBERO's working orientation (gripper down), where the maps are used."""
    return frames.axis_angle_to_matrix(RNG.uniform(-spread, spread, (n, 3))) @ DOWN


def _base(yaw):
    return frames.euler_xyz_to_matrix(np.array([0.0, 0.0, yaw]))


def test_euler_and_axis_angle_are_the_policys_own_rotation_formats():
    from geovla_jax.shared.transforms import rotation_matrix

    rpy = RNG.uniform([-np.pi, -1.4, -np.pi], [np.pi, 1.4, np.pi], (64, 3))
    np.testing.assert_allclose(frames.euler_xyz_to_matrix(rpy), rotation_matrix(rpy, "euler_xyz"), atol=1e-6)
    np.testing.assert_allclose(frames.matrix_to_euler_xyz(frames.euler_xyz_to_matrix(rpy)), rpy, atol=1e-9)
    vec = RNG.normal(size=(64, 3))
    vec *= RNG.uniform(0, np.pi - 1e-3, (64, 1)) / np.linalg.norm(vec, axis=-1, keepdims=True)
    np.testing.assert_allclose(frames.axis_angle_to_matrix(vec), rotation_matrix(vec, "axis_angle"), atol=1e-6)
    np.testing.assert_allclose(frames.matrix_to_axis_angle(frames.axis_angle_to_matrix(vec)), vec, atol=1e-9)


@pytest.mark.parametrize("vec", [[0.0, 0.0, 0.0], [1e-10, 0, 0], [np.pi, 0, 0], [0, -np.pi, 0],
                                 [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0]])
def test_axis_angle_log_is_stable_at_zero_and_at_pi(vec):
    rot = frames.axis_angle_to_matrix(np.array(vec))
    back = frames.matrix_to_axis_angle(rot)
    np.testing.assert_allclose(frames.axis_angle_to_matrix(back), rot, atol=1e-9)
    assert np.linalg.norm(back) <= np.pi + 1e-9


@pytest.mark.parametrize("base_yaw", [0.0, 0.7])
def test_our_action_to_libero_reaches_our_goal_pose_through_libero_s_controller_rule(base_yaw):
    """Ours -> LIBERO: the goal OSC_POSE computes from LIBERO's action (world position + 0.05 a, then
    exp(0.5 aa) @ R) is the pose our action names (base position + 0.05 a, Euler angles + 0.5 d)."""
    n, base_rot = 50, _base(base_yaw)
    cur = _random_rotations(n)                                            # R_base<-ee
    ours = np.concatenate([RNG.uniform(-0.7, 0.7, (n, 3)), RNG.uniform(-0.4, 0.4, (n, 3)), RNG.choice([-1, 1], (n, 1))], -1)
    lib = frames.libero_action(ours, cur, base_rot)
    assert np.abs(lib[:, :6]).max() <= 1.0 + 1e-6            # inside robosuite's clip: nothing lost
    np.testing.assert_allclose(np.einsum("ij,nj->ni", base_rot, ours[:, :3]) * 0.05, lib[:, :3] * 0.05, atol=1e-7)
    goal_world = frames.axis_angle_to_matrix(lib[:, 3:6].astype(np.float64) * 0.5) @ (base_rot @ cur)
    goal_ours = frames.euler_xyz_to_matrix(frames.matrix_to_euler_xyz(cur) + ours[:, 3:6] * 0.5)
    np.testing.assert_allclose(base_rot.T @ goal_world, goal_ours, atol=2e-6)
    np.testing.assert_array_equal(lib[:, 6], ours[:, 6])


@pytest.mark.parametrize("base_yaw", [0.0, -1.1])
def test_libero_action_to_ours_names_the_goal_libero_s_controller_sets(base_yaw):
    """LIBERO -> ours (the re-render's direction): the same goal both ways, and LIBERO's action again
    where ours lies in our box."""
    n, base_rot = 50, _base(base_yaw)
    cur = _random_rotations(n)
    lib = np.concatenate([RNG.uniform(-1, 1, (n, 6)), RNG.choice([-1.0, 1.0], (n, 1))], -1)
    ours = frames.our_action(lib, cur, base_rot)
    goal_world = frames.axis_angle_to_matrix(lib[:, 3:6] * 0.5) @ (base_rot @ cur)
    goal_ours = frames.euler_xyz_to_matrix(frames.matrix_to_euler_xyz(cur) + ours[:, 3:6].astype(np.float64) * 0.5)
    np.testing.assert_allclose(base_rot.T @ goal_world, goal_ours, atol=2e-6)
    np.testing.assert_allclose(base_rot @ ours[:, :3].T, lib[:, :3].T, atol=1e-6)
    inside = np.abs(ours).max(-1) <= 1.0      # our box is [-1, 1]: rows outside it clip on the way back
    assert inside.mean() > 0.3
    np.testing.assert_allclose(frames.libero_action(ours, cur, base_rot)[inside], lib[inside], atol=2e-5)


def test_gripper_sign_and_clipping():
    cur = np.stack([DOWN] * 3)
    ours = np.array([[2.0, 0, 0, 0, 0, 0, 0.0], [0, 0, 0, 0, 0, 0, 0.3], [0, 0, 0, 0, 0, 0, -0.2]])
    lib = frames.libero_action(ours, cur, np.eye(3))
    np.testing.assert_array_equal(lib[:, 6], [-1, 1, -1])        # ours: <= 0 opens
    assert lib[0, 0] == 1.0                                      # our box is [-1, 1]
    np.testing.assert_array_equal(frames.our_action(np.array([[0, 0, 0, 0, 0, 0, 0.0]]), cur[:1], np.eye(3))[0, 6], -1)


def test_state_vector_is_the_grip_site_pose_in_the_base_frame_and_finger_openings():
    base_pos, base_rot = np.array([-0.66, 0.1, 0.912]), _base(0.3)
    ee_base = np.array([0.45, -0.05, 0.2])
    rot_base = _random_rotations(1)[0]
    state = frames.ee_state(base_pos, base_rot, base_pos + base_rot @ ee_base, base_rot @ rot_base,
                            np.array([0.031, -0.029]))
    assert state.shape == (8,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:3], ee_base, atol=1e-6)
    np.testing.assert_allclose(frames.euler_xyz_to_matrix(state[3:6].astype(np.float64)), rot_base, atol=1e-6)
    np.testing.assert_allclose(state[6:], [0.031, 0.029], atol=1e-7)


def test_camera_extrinsics_turn_mujoco_axes_into_opencv_and_project_a_point_to_its_pixel():
    """A MuJoCo camera with identity xmat looks down world -z with image-up = world +y."""
    base_pos = np.array([-0.5, 0.0, 0.9])
    cam_pos = np.array([0.2, 0.1, 1.6])
    ext = frames.camera_extrinsics(cam_pos, np.eye(3), base_pos, np.eye(3)).astype(np.float64)
    np.testing.assert_allclose(ext[:3, 2], [0, 0, -1])           # optical axis
    np.testing.assert_allclose(ext[:3, 1], [0, -1, 0])           # image down
    np.testing.assert_allclose(ext[:3, 3], cam_pos - base_pos, atol=1e-6)
    k = frames.camera_intrinsics(45.0, 128, 96).astype(np.float64)
    assert k[0, 2] == 47.5 and k[1, 2] == 63.5 and np.isclose(k[1, 1], 64 / np.tan(np.deg2rad(22.5)))
    point_world = cam_pos + np.array([0.05, 0.1, -0.7])          # right of and above the axis, 0.7 m ahead
    cam = np.linalg.inv(ext) @ np.append(point_world - base_pos, 1.0)
    u, v = k[0, 0] * cam[0] / cam[2] + k[0, 2], k[1, 1] * cam[1] / cam[2] + k[1, 2]
    assert np.isclose(cam[2], 0.7) and u > k[0, 2] and v < k[1, 2]      # right, and up in the image


def test_zbuffer_to_metres_hits_the_clip_planes_and_is_monotone():
    near, far = 0.001 * 10.6, 50 * 10.6
    d = np.array([[[0.0], [0.5], [0.99], [1.0]]])
    m = frames.depth_metres(d, 0.001, 50.0, 10.6)
    assert m.shape == (1, 4)
    np.testing.assert_allclose(m[0, [0, 3]], [near, far], rtol=1e-6)
    assert np.all(np.diff(m[0]) > 0)
    with pytest.raises(frames.FrameError, match=r"must lie in \[0, 1\]"):
        frames.depth_metres(np.array([1.5]), 0.001, 50.0, 10.6)


def test_upright_flips_rows_only():
    img = np.arange(2 * 3 * 4 * 3).reshape(2, 3, 4, 3)
    np.testing.assert_array_equal(frames.upright(img, "opengl"), img[:, ::-1])
    depth = img[..., 0]
    np.testing.assert_array_equal(frames.upright(depth, "opengl", row_axis=-2), depth[:, ::-1])
    assert frames.upright(img, "opencv") is not None and np.array_equal(frames.upright(img, "opencv"), img)
    with pytest.raises(frames.FrameError, match="IMAGE_CONVENTION"):
        frames.upright(img, "directx")


@pytest.mark.parametrize("call,name", [
    (lambda: frames.libero_action(np.zeros(6), np.eye(3), np.eye(3)), "action"),
    (lambda: frames.our_action(np.zeros(7), np.eye(4), np.eye(3)), "ee_rot_base"),
    (lambda: frames.ee_state(np.zeros(3), np.eye(3), np.zeros(3), np.eye(3), np.zeros(3)), "gripper_qpos"),
])
def test_a_wrong_shape_names_the_array(call, name):
    with pytest.raises(frames.FrameError, match=name):
        call()


# ---------------------------------------------------------------- what LIBERO's venv imports

LIBERO_SIDE = ("frames", "envs", "demos", "replay", "record", "evaluate", "progress")
THIRD_PARTY_ALLOWED = {"numpy", "h5py", "robosuite", "libero", "mujoco"}
OURS_ALLOWED = {"geovla_jax.serving.client", "geovla_jax.serving.strategies", "geovla_jax.evaluation.reports",
                "geovla_jax.shared.files", "geovla_jax.sim.suites"} | {f"geovla_jax.libero.{m}" for m in LIBERO_SIDE}
PARENTS = ("geovla_jax", "geovla_jax.libero", "geovla_jax.serving", "geovla_jax.evaluation", "geovla_jax.shared",
           "geovla_jax.sim")


def test_libero_side_modules_import_only_numpy_the_stdlib_robosuite_and_numpy_only_modules():
    import sys

    root = pathlib.Path(frames.__file__).parent
    bad = []
    for name in LIBERO_SIDE:
        path = root / f"{name}.py"
        if not path.exists():
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            for mod in mods:
                top = mod.split(".")[0]
                if top == "geovla_jax":
                    if mod not in OURS_ALLOWED and mod not in PARENTS:
                        bad.append(f"{name}.py imports {mod}")
                elif top not in THIRD_PARTY_ALLOWED and top not in sys.stdlib_module_names and top != "__future__":
                    bad.append(f"{name}.py imports {mod}")
    assert not bad, bad
    for parent in PARENTS[1:]:        # a package's __init__ runs on import: none may import JAX
        init = pathlib.Path(frames.__file__).parents[1] / parent.split(".")[1] / "__init__.py"
        tree = ast.parse(init.read_text())
        assert not [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom)) and
                    not (isinstance(n, ast.Import) and n.names[0].name == "importlib")], f"{init} imports at load time"

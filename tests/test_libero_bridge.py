"""The LIBERO bridge end to end against a real robosuite 1.4.0 + MuJoCo 2.3.7 in a side venv, on robosuite's
own Lift task (its assets ship in the wheel): a recorded demo replays to its states and becomes RLDS the
loader reads; a depth pixel back-projects to the point MuJoCo's ray caster reports; the evaluation client
runs episodes against the policy server with a tiny checkpoint.

The side venv is named by GEOVLA_ROBOSUITE_PYTHON (its python); .ci/run makes one (.ci/robosuite_venv.sh)
and sets GEOVLA_REQUIRE_ROBOSUITE=1, which turns a missing venv into a failure instead of a skip. What
needs LIBERO's own assets is checked by hand (README, "LIBERO itself").
"""

import json
import os
import subprocess
import threading

import numpy as np
import pytest
from robosuite_side import SIDE_PYTHON, needs_robosuite

HERE = os.path.dirname(os.path.abspath(__file__))
pytestmark = needs_robosuite
SIZE = 32


@pytest.fixture(scope="module")
def side():
    """side(*args) runs the side venv's python (this repository on its PYTHONPATH, EGL unless MUJOCO_GL
    says otherwise) and returns its stdout; a failure shows its stderr."""
    from geovla_jax.libero.rerender import worker_env

    assert SIDE_PYTHON and os.path.exists(SIDE_PYTHON), f"GEOVLA_ROBOSUITE_PYTHON={SIDE_PYTHON!r} does not exist"
    env = worker_env("")

    def run(*args, timeout=600):
        proc = subprocess.run([SIDE_PYTHON, *args], env=env, capture_output=True, text=True, timeout=timeout)
        assert proc.returncode == 0, f"{' '.join(args[:3])} failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}"
        return proc.stdout

    versions = run("-c", "import mujoco, robosuite, numpy; print(mujoco.__version__, robosuite.__version__, numpy.__version__)")
    mj, rs, npv = versions.split()
    assert (mj, rs) == ("2.3.7", "1.4.0") and npv < "2", versions
    return run


REWRITE_ASSETS = """
import sys, h5py
with h5py.File(sys.argv[1], "r+") as f:
    g = f["data/demo_0"]
    xml = g.attrs["model_file"]
    xml = xml.decode() if isinstance(xml, bytes) else xml
    cut = xml.index("/robosuite/models/assets/")
    start = xml.rindex('"', 0, cut) + 1
    g.attrs["model_file"] = xml.replace(xml[start:cut], "/home/someone/else/site-packages")
    print(g["actions"].shape[0])
"""
READ_ACTIONS = """
import sys, numpy as np, h5py
with h5py.File(sys.argv[1], "r") as f:
    np.save(sys.argv[2], f["data/demo_0/actions"][()])
"""


def test_a_recorded_demo_replays_to_its_states_and_becomes_rlds_the_loader_reads(side, tmp_path):
    """Record a scripted Lift demo in LIBERO's HDF5 layout, move its asset paths to another machine's, and
    re-render it: the replay reproduces every recorded state exactly, drops the 5 settle no-ops, and
    writes our RLDS layout, whose actions map back to the recorded LIBERO actions through the stored state
    and which the training loader batches."""
    import tensorflow_datasets as tfds

    from geovla_jax.configs import libero as libero_config
    from geovla_jax.data import train_batches
    from geovla_jax.libero import frames
    from geovla_jax.libero.rerender import rerender

    demo = tmp_path / "lift_demo.hdf5"
    side("-m", "geovla_jax.libero.record", "--robosuite_task=Lift", "--demos=1", f"--out={demo}", "--image_size=0")
    steps = int(side("-c", REWRITE_ASSETS, str(demo)))
    data_dir = tmp_path / "tfds"
    summary = rerender([str(demo)], data_dir=str(data_dir), name="lift_depth", libero_python=SIDE_PYTHON,
                       image_size=SIZE, workers=1, progress=False)
    row = summary["files"][0]
    assert (row["demos"], row["kept"], row["noops_dropped"], row["steps_kept"]) == (1, 1, 5, steps - 5)
    assert row["max_state_error"] == 0.0                   # qpos and qvel, every step

    episode = next(iter(tfds.as_numpy(tfds.builder_from_directory(summary["path"]).as_dataset("train"))))
    got = list(episode["steps"])
    obs = {k: np.stack([s["observation"][k] for s in got]) for k in got[0]["observation"]}
    assert obs["image"].shape == (steps - 5, SIZE, SIZE, 3) and obs["depth"].shape == (steps - 5, SIZE, SIZE)
    assert obs["wrist_image"].shape == obs["image"].shape and obs["wrist_depth"].shape == obs["depth"].shape
    assert {s["language_instruction"].decode() for s in got} == {"lift the red cube"}
    ours = np.stack([s["action"] for s in got])
    side("-c", READ_ACTIONS, str(demo), str(tmp_path / "actions.npy"))
    recorded = np.load(tmp_path / "actions.npy")[5:]       # the settle steps are the no-ops dropped
    rot = frames.euler_xyz_to_matrix(obs["state"][:, 3:6].astype(np.float64))
    np.testing.assert_allclose(frames.libero_action(ours, rot, np.eye(3)), recorded, atol=1e-4)   # Lift's base: axis-aligned

    config = libero_config.get_config("tiny")
    config.data.source, config.data.data_dir, config.data.datasets = "rlds", str(data_dir), (("lift_depth", 1.0),)
    config.train.global_batch, config.data.shuffle_buffer = 4, 64
    batch = next(train_batches.make_train_iterator(config, seed=0))
    assert batch["image"].shape[0] == 4 and np.isfinite(batch["depth"]).all()


@pytest.fixture(scope="module")
def lift_probe(side, tmp_path_factory):
    """tests/libero_side/lift_probe.py's npz: MuJoCo's ray hits per pixel, and the goals robosuite's
    controller set for our actions."""
    out = tmp_path_factory.mktemp("probe") / "probe.npz"
    side(os.path.join(HERE, "libero_side", "lift_probe.py"), str(out), "64")
    return dict(np.load(out))


def test_a_depth_pixel_back_projects_to_the_point_mujocos_ray_caster_reports(lift_probe):
    """Our depth, K and camera -> base, back-projected by the model's own point-map code, land on the
    points mj_ray finds along each pixel's ray (rays from MuJoCo's camera definition, not our K); the same
    depth upside down does not; the red cube's MuJoCo position projects onto the red pixels of the RGB
    image, whose depth back-projects onto the cube."""
    import jax.numpy as jnp

    from geovla_jax.shared.geometry import depth_to_points, project_points

    z = lift_probe
    for cam in ("", "wrist_"):                            # agentview, eye-in-hand
        rows, cols = z[cam + "pixels"].T
        k, ext = z[cam + "camera_intrinsics"], z[cam + "camera_extrinsics"]
        points = np.asarray(depth_to_points(z[cam + "depth"], k, ext, np.zeros(3))[0])
        err = np.linalg.norm(points[rows, cols] - z[cam + "hits"], axis=-1)
        assert len(err) > 500 and np.percentile(err, 99) < 1e-3 and err.max() < 5e-3, (cam, np.percentile(err, [50, 99, 100]))
        flipped = np.asarray(depth_to_points(z[cam + "depth"][::-1], k, ext, np.zeros(3))[0])
        assert np.median(np.linalg.norm(flipped[rows, cols] - z[cam + "hits"], axis=-1)) > 0.01, cam
    points = np.asarray(depth_to_points(z["depth"], z["camera_intrinsics"], z["camera_extrinsics"], np.zeros(3))[0])
    u, v, _ = np.asarray(project_points(jnp.asarray(z["cube"][None]), z["camera_intrinsics"], z["camera_extrinsics"]))[0]
    rgb = z["image"].astype(int)
    red = (rgb[..., 0] > 2 * rgb[..., 1:].max(-1)) & (rgb[..., 0] > 30)       # robosuite's Lift cube is red
    rr, cc = np.nonzero(red)
    assert len(rr) >= 4 and abs(rr.mean() - v) < 1.5 and abs(cc.mean() - u) < 1.5, (rr.mean(), cc.mean(), v, u)
    assert np.linalg.norm(points[red] - z["cube"], axis=-1).max() < 0.04       # RGB and depth are one image


def test_our_action_mapped_to_libero_s_sets_the_goal_our_action_names_in_robosuite_s_controller(lift_probe):
    """Ours -> LIBERO's through the real OSC_POSE controller: the goal it sets is the state before plus our
    base-frame position delta, and Euler angles plus our increments."""
    from geovla_jax.libero import frames

    z = lift_probe
    before, ours = z["before"].astype(np.float64), z["ours"]
    np.testing.assert_allclose(z["goal_pos"], before[:, :3] + 0.05 * ours[:, :3], atol=1e-6)
    goal = frames.euler_xyz_to_matrix(before[:, 3:6] + 0.5 * ours[:, 3:6])
    np.testing.assert_allclose(z["goal_rot"], goal, atol=1e-5)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory, tiny_config, tiny_model):
    """A tiny GeoVLA checkpoint directory, as train.py writes it."""
    import jax
    import jax.numpy as jnp

    from geovla_jax import checkpoints
    from geovla_jax.training.optimizer import make_optimizer
    from geovla_jax.training.state import TrainState

    stats = {"action": {"q01": [-0.5] * 6 + [-1.0], "q99": [0.5] * 6 + [1.0]}, "gripper": {"open": -1.0, "close": 1.0}}
    params = tiny_model[1]
    zero = jnp.zeros((), jnp.int32)
    state = TrainState(step=zero + 1, params=params, opt_state=make_optimizer(tiny_config, params).init(params),
                       rng=jax.random.PRNGKey(0), nonfinite_steps=zero, nonfinite_total=zero)
    workdir = str(tmp_path_factory.mktemp("bridge_ckpt"))
    ckpt = checkpoints.Checkpointer(workdir, tiny_config)
    ckpt.save(1, state, stats, force=True)
    ckpt.close()
    return workdir


def test_the_client_server_loop_runs_episodes_with_a_tiny_checkpoint(side, tmp_path, tiny_checkpoint):
    """LIBERO's evaluation client, two env processes, against the policy server: every step's observation
    is a valid request, the envs needing a chunk share one call padded to 2 rows, eval.py's JSON and
    table come out, and a rerun resumes without a call."""
    from geovla_jax.evaluation.reports import results_table
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.server import make_server

    policy = GeoVLAPolicy.load(tiny_checkpoint)
    rows, act = [], policy.act

    def counted(obs, seed=None):
        rows.append(len(obs["image"]))
        assert obs["image"].shape[1:] == (SIZE, SIZE, 3) and obs["state"].shape[1:] == (8,)
        return act(obs, seed=seed)

    policy.act = counted
    server = make_server(policy, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url = "http://%s:%d" % server.server_address[:2]
    out = tmp_path / "eval"
    args = ["-m", "geovla_jax.libero.evaluate", f"--server={url}", "--robosuite_task=Lift", "--episodes_per_task=2",
            "--workers=2", "--max_steps=10", f"--image_size={SIZE}", f"--out={out}"]
    try:
        side(*args)
        result = json.loads((out / "robosuite_Lift.json").read_text())
        assert result["complete"] and result["episodes"] == 2
        assert [(e["init_id"], e["length"] if not e["success"] else 10) for e in result["episodes_done"]] == [(0, 10), (1, 10)]
        assert result["policy_calls"] == len(rows) >= 2 and set(rows) == {2}     # one shape: padded to the envs
        assert (out / "robosuite_Lift.md").read_text() == results_table(result)
        side(*args)                                       # resumes: nothing left to run
        assert len(rows) == result["policy_calls"]
    finally:
        server.shutdown()
        server.server_close()
        thread.join()

"""LIBERO's HDF5 demonstration layout (geovla_jax/libero/demos.py): what DemoWriter writes, file_info and
load_demo read back; a file outside the layout is refused naming the file and field. (h5py only: runs
without robosuite.)"""

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from geovla_jax.libero import demos  # noqa: E402


def _write(path, lengths=(4, 3)):
    rng = np.random.default_rng(0)
    with demos.DemoWriter(str(path), env_name="Lift", instruction="lift the red cube") as w:
        for t in lengths:
            w.add(actions=rng.uniform(-1, 1, (t, 7)), states=rng.normal(size=(t, 32)),
                  obs={"agentview_rgb": np.zeros((t, 8, 8, 3), np.uint8), "gripper_states": np.zeros((t, 2))},
                  robot_states=np.zeros((t, 9)), model_file="<mujoco/>")
    return w


def test_written_demos_read_back_in_libero_s_layout(tmp_path):
    path = tmp_path / "lift_demo.hdf5"
    _write(path, lengths=(4, 3) + (2,) * 9)                     # demo_10 sorts after demo_9
    info = demos.file_info(str(path))
    assert info["demos"] == [f"demo_{i}" for i in range(11)]
    assert (info["env_name"], info["instruction"], info["bddl_file"], info["suite"]) == ("Lift", "lift the red cube", "", "")
    demo = demos.load_demo(str(path), "demo_1")
    assert demo["actions"].shape == (3, 7) and demo["states"].shape == (3, 32) and demo["model_file"] == "<mujoco/>"
    with h5py.File(path) as f:
        g = f["data"]
        assert g.attrs["num_demos"] == 11 and g.attrs["total"] == 4 + 3 + 18
        assert json.loads(g.attrs["problem_info"])["language_instruction"] == "lift the red cube"
        np.testing.assert_array_equal(g["demo_0"].attrs["init_state"], g["demo_0/states"][0])
        assert list(g["demo_1/dones"]) == [0, 0, 1] and g["demo_1/obs/agentview_rgb"].shape == (3, 8, 8, 3)


def test_files_outside_the_layout_are_refused_naming_file_and_field(tmp_path):
    with pytest.raises(demos.DemoFileError, match="no such demonstration file"):
        demos.file_info(str(tmp_path / "missing.hdf5"))
    bare = tmp_path / "bare.hdf5"
    with h5py.File(bare, "w") as f:
        f.create_group("episodes")
    with pytest.raises(demos.DemoFileError, match=r"bare.hdf5: no 'data' group"):
        demos.file_info(str(bare))
    path = tmp_path / "lift_demo.hdf5"
    _write(path)
    with h5py.File(path, "r+") as f:
        del f["data/demo_0/states"]
        f["data/demo_1/actions"][...] = 0
        del f["data/demo_1/states"]
        f["data/demo_1"].create_dataset("states", data=np.zeros((2, 32)))
    with pytest.raises(demos.DemoFileError, match=r"data/demo_0 has no 'states'"):
        demos.load_demo(str(path), "demo_0")
    with pytest.raises(demos.DemoFileError, match=r"data/demo_1/states must be \[T=3"):
        demos.load_demo(str(path), "demo_1")
    with pytest.raises(demos.DemoFileError, match=r"no data/demo_7"):
        demos.load_demo(str(path), "demo_7")

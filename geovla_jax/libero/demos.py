"""LIBERO's HDF5 demonstration layout (the one its scripts/create_dataset.py writes): read it, and write
recordings in it (runs in LIBERO's venv: h5py, numpy).

    data/                     attrs: env_name, problem_info (JSON: problem_name, domain_name,
                              language_instruction), bddl_file_name, bddl_file_content, env_args (JSON),
                              macros_image_convention, num_demos, total
      demo_<i>/               attrs: num_samples, model_file (MJCF), init_state
        actions   [T, 7]      LIBERO's OSC_POSE actions
        states    [T, 1+nq+nv] the flat sim state before each action (states[0] = the initial state)
        robot_states [T, 9]   gripper qpos (2), eef pos (3), eef quat (4, xyzw)
        rewards, dones [T]    uint8, 1 on the last step
        obs/                  agentview_rgb, eye_in_hand_rgb [T, H, W, 3] (as robosuite returns them:
                              upside down under its "opengl" convention), gripper_states [T, 2],
                              joint_states [T, 7], ee_states [T, 6], ee_pos [T, 3], ee_ori [T, 3]

A recording made by robosuite's own task (no BDDL) has env_name = the task ("Lift") and empty BDDL attrs.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np


class DemoFileError(ValueError):
    """A demonstration file is not in LIBERO's layout; the message names the file and the field."""


def demo_keys(group) -> list[str]:
    """`demo_<i>` keys in numeric order (demo_2 before demo_10)."""
    keys = [k for k in group.keys() if re.fullmatch(r"demo_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _attr(attrs, name, path, default=None):
    if name not in attrs:
        if default is not None:
            return default
        raise DemoFileError(f"{path}: data/ has no attribute {name!r} (LIBERO's layout; it has {sorted(attrs)})")
    value = attrs[name]
    return value.decode() if isinstance(value, bytes) else value


def file_info(path: str) -> dict:
    """What a demonstration file is of: env_name, instruction, bddl_file (basename, '' for robosuite
    tasks), suite (the BDDL's folder, '' if none) and its demo keys."""
    import h5py

    if not os.path.exists(path):
        raise DemoFileError(f"{path}: no such demonstration file")
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DemoFileError(f"{path}: no 'data' group (LIBERO's layout); it has {sorted(f.keys())}")
        attrs = f["data"].attrs
        problem = json.loads(_attr(attrs, "problem_info", path, "{}"))
        bddl = _attr(attrs, "bddl_file_name", path, "")
        keys = demo_keys(f["data"])
        if not keys:
            raise DemoFileError(f"{path}: data/ holds no demo_<i> groups")
        env_name = _attr(attrs, "env_name", path, "") or _attr(attrs, "env", path, "")
    return {"path": path, "env_name": str(env_name), "instruction": problem.get("language_instruction", ""),
            "bddl_file": os.path.basename(bddl), "suite": os.path.basename(os.path.dirname(bddl)) if bddl else "",
            "demos": keys}


def load_demo(path: str, key: str) -> dict:
    """actions [T, 7] float64, states [T, S] float64 (states[0] is its start) and model_file (MJCF, '' if
    absent) of one demonstration."""
    import h5py

    with h5py.File(path, "r") as f:
        if f"data/{key}" not in f:
            raise DemoFileError(f"{path}: no data/{key}; it has {demo_keys(f['data'])}")
        g = f[f"data/{key}"]
        for name in ("actions", "states"):
            if name not in g:
                raise DemoFileError(f"{path}: data/{key} has no {name!r} (it has {sorted(g.keys())})")
        actions, states = np.asarray(g["actions"], np.float64), np.asarray(g["states"], np.float64)
        model_file = g.attrs.get("model_file", "")
        model_file = model_file.decode() if isinstance(model_file, bytes) else str(model_file)
    if actions.ndim != 2 or actions.shape[1] != 7 or not len(actions):
        raise DemoFileError(f"{path}: data/{key}/actions must be [T >= 1, 7], got {actions.shape}")
    if states.ndim != 2 or len(states) != len(actions):
        raise DemoFileError(f"{path}: data/{key}/states must be [T={len(actions)}, 1 + nq + nv], got {states.shape}")
    return {"actions": actions, "states": states, "model_file": model_file}


class DemoWriter:
    """Writes demonstrations into one file in LIBERO's layout; `add` one demo at a time, then `close`."""

    def __init__(self, path: str, *, env_name: str, instruction: str, problem_name: str = "",
                 domain_name: str = "", bddl_file_name: str = "", env_kwargs: dict | None = None):
        import h5py

        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._file = h5py.File(path, "w")
        self._data = self._file.create_group("data")
        problem = {"problem_name": problem_name, "domain_name": domain_name, "language_instruction": instruction}
        a = self._data.attrs
        a["env_name"] = env_name
        a["problem_info"] = json.dumps(problem)
        a["bddl_file_name"] = bddl_file_name
        a["bddl_file_content"] = open(bddl_file_name).read() if bddl_file_name else ""
        a["env_args"] = json.dumps({"type": 1, "env_name": env_name, "problem_name": problem_name,
                                    "bddl_file": bddl_file_name, "env_kwargs": env_kwargs or {}})
        a["macros_image_convention"] = "opengl"
        self.count, self.total = 0, 0

    def add(self, *, actions, states, obs: dict, robot_states, model_file: str = "") -> str:
        """One demo: actions [T, 7], states [T, S], obs {name: [T, ...]}, robot_states [T, 9]."""
        actions, states = np.asarray(actions, np.float64), np.asarray(states, np.float64)
        t = len(actions)
        if states.shape[0] != t or any(len(v) != t for v in obs.values()) or len(robot_states) != t:
            raise DemoFileError(f"demo_{self.count}: actions, states, robot_states and obs must all have T={t} rows")
        g = self._data.create_group(f"demo_{self.count}")
        o = g.create_group("obs")
        for name, value in obs.items():
            o.create_dataset(name, data=np.asarray(value))
        last = (np.arange(t) == t - 1).astype(np.uint8)
        for name, value in (("actions", actions), ("states", states), ("robot_states", np.asarray(robot_states)),
                            ("rewards", last), ("dones", last)):
            g.create_dataset(name, data=value)
        g.attrs["num_samples"] = t
        g.attrs["model_file"] = model_file
        g.attrs["init_state"] = states[0]
        self.count += 1
        self.total += t
        return g.name

    def close(self):
        self._data.attrs["num_demos"] = self.count
        self._data.attrs["total"] = self.total
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

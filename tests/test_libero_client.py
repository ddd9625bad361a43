"""The LIBERO evaluation client's bookkeeping (geovla_jax/libero/evaluate.py), which needs no robosuite:
eval.py's pairs and tables, resuming from its JSON, the padded batch. The client against a real robosuite
and server: tests/test_libero_bridge.py."""

import json

import numpy as np
import pytest

from geovla_jax.evaluation.reports import results_table
from geovla_jax.libero import evaluate
from geovla_jax.sim import suites


def _settings(**kw):
    return {k: 0 for k in evaluate.RESUME_KEYS} | {"suite": "libero_goal", "robosuite_task": "", "tasks": [7],
                                                   "strategy": "open_loop"} | kw


def test_results_are_eval_pys_table():
    pairs = suites.episode_pairs([0, 7], 2)          # the order of eval.py's MJX suites too
    done = {(0, 0): {"success": True, "length": 40}, (0, 1): {"success": False, "length": 300},
            (7, 0): {"success": True, "length": 60}}
    res = evaluate.results(_settings(tasks=[0, 7]), pairs, done, {0: "open the drawer", 7: "turn on the stove"},
                           300, calls=5, wall=1.0)
    assert (res["episodes"], res["successes"], res["complete"]) == (3, 2, False)
    assert [(t["task_id"], t["episodes"], t["successes"], t["mean_success_length"]) for t in res["tasks"]] == \
        [(0, 2, 1, 40.0), (7, 1, 1, 60.0)]
    table = results_table(res)
    assert "| 0 | open the drawer | 1/2 | 50.0% |" in table and "| **all** | libero_goal | 2/3 | **66.7%** |" in table


def test_a_rerun_resumes_from_the_json_and_other_settings_are_refused_by_name(tmp_path):
    path = tmp_path / "libero_goal.json"
    assert evaluate.resumed(str(path), _settings()) == {}
    path.write_text(json.dumps({"settings": _settings(), "episodes_done": [
        {"task_id": 7, "init_id": 3, "success": True, "length": 40}]}))
    assert evaluate.resumed(str(path), _settings() | {"seed": 0}) == {(7, 3): {"success": True, "length": 40}}
    with pytest.raises(ValueError, match=r"open_loop_steps=0 \(now 4\)"):
        evaluate.resumed(str(path), _settings(open_loop_steps=4))


def test_the_batch_is_padded_with_its_first_row_to_one_shape():
    frames = [{k: np.full((2, 2), i, np.float32) for k in evaluate.POLICY_KEYS} for i in (5, 6)]
    obs = evaluate.observation(frames, ["a", "b"], 4)
    assert obs["image"].shape == (4, 2, 2) and obs["instruction"] == ["a", "b", "a", "a"]
    np.testing.assert_array_equal(obs["state"][:, 0, 0], [5, 6, 5, 5])

"""bench/ablate.py end to end on the tiny model: tables from the evaluation files, and resumption."""

import json
import os

import pytest

import ablate
from tiny_slim import OVERRIDES

ARGS = ["--base=tiny", "--suite=libero_object", "--tasks=0", "--variants=full,random", "--seeds=0", "--steps=3",
        "--batch=4", "--ckpt_every=2", "--train_episodes=2", "--gen_batch=2", "--eval_episodes=2",
        "--eval_batch=2", "--max_steps=8", "--robustness", "--robustness_variants=full", "--kinds=camera,height",
        "--no_progress", *(f"--set={k}={v}" for k, v in OVERRIDES.items())]   # two variants compile here


def test_wilson_interval_matches_known_values():
    lo, hi = ablate.wilson(5, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)
    assert ablate.wilson(0, 10)[0] == 0.0 and round(ablate.wilson(0, 10)[1], 4) == 0.2775
    lo, hi = ablate.wilson(10, 10)
    assert round(hi, 12) == 1.0 and round(lo, 4) == 0.7225


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("ablate"))
    first = ablate.main([f"--root={root}", *ARGS])
    return root, first


@pytest.mark.slow
def test_every_unit_runs_once_and_the_tables_pool_the_evaluation_files(study):
    root, first = study
    # full: base + camera 15/30/45 + height H1/H2/H3 (the basket raised); random: base only, no training.
    assert first == {"trained_steps": 3, "evaluations": 8}
    assert not os.path.exists(os.path.join(root, "runs", "random", "seed0", "checkpoints"))
    evals = sorted(os.listdir(os.path.join(root, "runs", "full", "seed0", "eval")))
    assert evals == ["base.json", "camera_15.json", "camera_30.json", "camera_45.json", "height_H1.json",
                     "height_H2.json", "height_H3.json"]
    base = json.load(open(os.path.join(root, "runs", "full", "seed0", "eval", "base.json")))
    assert base["episodes"] == 2 and [t["task_id"] for t in base["tasks"]] == [0]
    table = open(os.path.join(root, "ablation.md")).read()
    row = next(line for line in table.splitlines() if line.startswith("| 2D vs 3D | GeoVLA"))
    lo, hi = ablate.wilson(base["successes"], 2)
    assert f"{100 * base['successes'] / 2:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | 2 |" in row
    assert any(line.startswith("| reference | uniform random actions") for line in table.splitlines())
    assert any(line.startswith("| 2D vs 3D | 2D baseline (no point branch) | – | 0 |") for line in table.splitlines())
    robust = open(os.path.join(root, "robustness.md")).read()
    assert "### camera on libero_object" in robust and "### height on libero_object" in robust
    assert "### support" not in robust      # not asked for
    camera = json.load(open(os.path.join(root, "runs", "full", "seed0", "eval", "camera_30.json")))
    assert camera["variation"] == {"kind": "camera", "level": 30}


@pytest.mark.slow   # shares the slow test's module fixture
def test_a_second_run_does_nothing_and_a_lost_unit_is_redone_alone(study):
    root, _ = study
    eval_dir = os.path.join(root, "runs", "full", "seed0", "eval")
    before = open(os.path.join(root, "ablation.md")).read()
    assert ablate.main([f"--root={root}", *ARGS]) == {"trained_steps": 0, "evaluations": 0}
    assert open(os.path.join(root, "ablation.md")).read() == before
    os.remove(os.path.join(eval_dir, "base.json"))
    assert ablate.main([f"--root={root}", *ARGS]) == {"trained_steps": 0, "evaluations": 1}
    assert open(os.path.join(root, "ablation.md")).read() == before   # evaluation is deterministic per seed

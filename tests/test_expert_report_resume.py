"""The expert report's resume: a --redo cut short keeps every task it did not reach (the 2026-12-25 device run
that lost libero_10's rows 4, 5, 6 and 8 when its time limit struck)."""
from geovla_jax.sim.tools.expert_report import resumed_rows

SETTINGS = dict(suite="libero_10", inits=50, seed=0, batch=250, robot="panda")
OLD = dict(settings=SETTINGS, wall_s=12.5,
           tasks={str(t): dict(task_id=t, successes=40 + t) for t in range(4)})


def test_a_redo_reruns_the_named_tasks_but_keeps_their_rows_until_replaced():
    kept, done, before = resumed_rows(OLD, SETTINGS, redo=[1, 3])
    assert sorted(kept) == [0, 1, 2, 3] and kept[3]["successes"] == 43
    assert sorted(done) == [0, 2]
    assert before == 12.5


def test_other_settings_or_no_report_resume_nothing():
    assert resumed_rows(OLD, dict(SETTINGS, batch=50)) == ({}, {}, 0.0)
    assert resumed_rows(None, SETTINGS) == ({}, {}, 0.0)
    kept, done, _ = resumed_rows(OLD, SETTINGS)
    assert kept == done and sorted(done) == [0, 1, 2, 3]

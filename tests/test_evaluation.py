"""Batched MJX evaluation: a replay of the expert reaches the expert's success; tables and reports."""

import json
import os

import jax
import numpy as np
import pytest

SUITE, TASKS, EPISODES, IMAGE = "libero_goal", (0, 1), 2, 16


class ReplayPolicy:
    """Plays back recorded actions [steps, N, 7] chunk by chunk (a 'policy' with GeoVLAPolicy's act)."""

    def __init__(self, actions, chunk=16):
        self.actions, self.chunk, self.t = actions, chunk, 0
        self.idle = np.concatenate([np.zeros(6), [-1.0]]).astype(np.float32)   # the expert's action when done

    def act(self, obs):
        b = np.shape(obs["image"])[0]
        assert b == self.actions.shape[1] and obs["state"].shape == (b, 8) and len(obs["instruction"]) == b
        out = np.broadcast_to(self.idle, (self.chunk, b, 7)).copy()
        tape = self.actions[self.t:self.t + self.chunk]
        out[:len(tape)] = tape
        self.t += self.chunk
        return np.swapaxes(out, 0, 1)


@pytest.fixture(scope="module")
def env():
    from geovla_jax.sim import env as sim_env
    return sim_env.make_env(SUITE, image_size=IMAGE)


@pytest.fixture(scope="module")
def expert_run(env):
    """The scripted expert on 2 tasks x 2 episodes in evaluation order, with its actions recorded."""
    from geovla_jax.evaluation import episode_pairs
    from geovla_jax.sim import expert

    pairs = episode_pairs(len(env.tasks), EPISODES, TASKS)
    t_ids, i_ids = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    # The expert's step loop records actions only with observations; that is what it replays.
    return expert.run(env, t_ids, i_ids, jax.random.PRNGKey(0), max_steps=80, observe=True)


def test_episode_pairs_cover_tasks_times_fixed_initial_states():
    from geovla_jax.evaluation import episode_pairs

    assert episode_pairs(10, 3, [4, 1]) == [(4, 0), (4, 1), (4, 2), (1, 0), (1, 1), (1, 2)]
    assert episode_pairs(2, 52)[50:53] == [(0, 0), (0, 1), (1, 0)]      # 50 fixed states, then wrap
    with pytest.raises(ValueError, match=r"task ids \[10\]"):
        episode_pairs(10, 1, [10])


def test_replaying_the_expert_reaches_the_experts_success(env, expert_run, tmp_path):
    from geovla_jax.evaluation import evaluate
    from geovla_jax.serving.strategies import OpenLoop

    assert expert_run["success"].all()                  # the expert solves these 4 episodes
    policy = ReplayPolicy(expert_run["actions"])
    res = evaluate(policy, SUITE, episodes_per_task=EPISODES, task_ids=TASKS, env=env, batch_size=4,
                   max_steps=80, strategy_fn=lambda: OpenLoop(16), num_videos=1, video_dir=str(tmp_path),
                   progress=False)
    assert res["episode_success"] == expert_run["success"].tolist()
    assert [t["success_rate"] for t in res["tasks"]] == [1.0, 1.0] and res["success_rate"] == 1.0
    np.testing.assert_allclose([t["mean_success_length"] for t in res["tasks"]],
                               [expert_run["length"][:2].mean(), expert_run["length"][2:].mean()])
    # Open loop over 16-action chunks: one query per 16 control steps until the last success.
    assert res["policy_calls"] == -(-int(expert_run["length"].max()) // 16)
    gifs = [f for f in os.listdir(tmp_path) if f.endswith(".gif")]
    assert gifs == ["libero_goal_task0_init0.gif"]


def test_the_scanned_rollout_equals_a_step_by_step_loop(env, expert_run):
    """Blocks of 16 actions in one scan vs one host step at a time: same successes, first-success steps,
    policy calls and frames; 40 steps cut the third block (steps past max_steps change nothing)."""
    from geovla_jax.evaluation import episode_pairs, observation, rollout
    from geovla_jax.serving.strategies import OpenLoop

    pairs = episode_pairs(len(env.tasks), EPISODES, TASKS)
    t_ids, i_ids = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    max_steps = 40
    out = rollout(env, ReplayPolicy(expert_run["actions"]), t_ids, i_ids, strategy=OpenLoop(16),
                  max_steps=max_steps, record=1)

    policy, strategy = ReplayPolicy(expert_run["actions"]), OpenLoop(16)
    state = env.reset(jax.random.PRNGKey(0), t_ids, i_ids)
    success, length = np.zeros(4, bool), np.full(4, max_steps)
    frames, calls = [], []
    for t in range(max_steps):
        obs = observation(env, state, t_ids)
        frames.append(obs["image"][:1])
        action = strategy(lambda: calls.append(t) or policy.act(obs))
        state = env.step(state, np.clip(action, -1.0, 1.0))
        ok = np.asarray(env.success(state))
        length[ok & ~success] = t + 1
        success |= ok
        if success.all():
            break
    assert 0 < success.sum() < 4                    # some episodes end inside the cut, some do not
    np.testing.assert_array_equal(out["success"], success)
    np.testing.assert_array_equal(out["length"], length)
    assert out["policy_calls"] == len(calls) == 3
    np.testing.assert_array_equal(out["frames"], np.stack(frames))


def test_random_actions_fall_short_of_the_expert(env):
    from geovla_jax.evaluation import RandomPolicy, evaluate

    res = evaluate(RandomPolicy(seed=1), SUITE, episodes_per_task=EPISODES, task_ids=TASKS, env=env,
                   batch_size=4, max_steps=30, progress=False)
    assert res["success_rate"] < 1.0 and res["episodes"] == 4 and [t["episodes"] for t in res["tasks"]] == [2, 2]


def test_a_split_batch_evaluates_every_episode_once_in_order(env):
    from geovla_jax.evaluation import evaluate

    seen = []

    class Still:
        def act(self, obs):
            seen.append(list(obs["instruction"]))
            return np.zeros((len(obs["image"]), 16, 7), np.float32)

    # 2 tasks x 3 episodes in batches of 4: the second batch holds 2 episodes, padded to 4 worlds.
    res = evaluate(Still(), SUITE, episodes_per_task=3, task_ids=TASKS, env=env, batch_size=4, max_steps=3,
                   progress=False)
    assert res["episodes"] == 6 and [t["episodes"] for t in res["tasks"]] == [3, 3]
    assert res["episode_success"] == [False] * 6
    a, b = env.tasks[0].instruction, env.tasks[1].instruction
    assert seen == [[a, a, a, b], [b, b, b, b]]


def test_policy_output_of_the_wrong_shape_is_rejected(env):
    from geovla_jax.evaluation import evaluate

    bad = type("Bad", (), {"act": lambda self, obs: np.zeros((len(obs["image"]), 16, 6), np.float32)})()
    with pytest.raises(ValueError, match=r"policy.act returned shape \(4, 16, 6\)"):
        evaluate(bad, SUITE, episodes_per_task=2, task_ids=TASKS, env=env, max_steps=2, progress=False)


def test_camera_sweep_evaluates_every_level_with_the_camera_moved(env):
    from geovla_jax.evaluation import comparison_table, sweep_variation

    seen = {}

    class Recorder:
        level = None

        def act(self, obs):
            seen.setdefault(self.level, (obs["camera_extrinsics"][0].copy(), obs["image"][0].copy()))
            return np.zeros((len(obs["image"]), 16, 7), np.float32)

    rec = Recorder()
    levels = []
    original = env.reset

    def reset(rng, t, i, variation=None):      # note which level each rollout runs at
        rec.level = variation["level"]
        levels.append(variation["level"])
        return original(rng, t, i, variation=variation)

    env.reset = reset
    try:
        out = sweep_variation(rec, SUITE, "camera", episodes_per_task=EPISODES, task_ids=TASKS, env=env,
                              batch_size=4, max_steps=1, progress=False)
    finally:
        del env.reset
    assert list(out) == ["0", "15", "30", "45"] and levels == [0, 15, 30, 45]
    assert all(r["variation"]["kind"] == "camera" for r in out.values())
    eye = {lvl: ext[:3, 3] for lvl, (ext, _) in seen.items()}
    # Rotated about a vertical axis: the eye keeps its height, moves sideways, and the view changes.
    assert all(abs(eye[lvl][2] - eye[0][2]) < 1e-5 for lvl in eye)
    assert all(np.linalg.norm(eye[lvl][:2] - eye[0][:2]) > 0.02 for lvl in (15, 30, 45))
    assert not np.array_equal(seen[0][1], seen[45][1])
    table = comparison_table({f"camera = {k}": v for k, v in out.items()}, "camera")
    assert table.count("| camera = ") == 4


def test_tables_and_report_files_hold_the_results(tmp_path):
    from geovla_jax.evaluation import comparison_table, results_table, write_report

    res = {"suite": "s", "episodes": 3, "successes": 2, "success_rate": 2 / 3,
           "tasks": [{"task_id": 0, "instruction": "open it", "episodes": 2, "successes": 2, "success_rate": 1.0},
                     {"task_id": 3, "instruction": "turn it", "episodes": 1, "successes": 0, "success_rate": 0.0}]}
    table = results_table(res)
    assert "| 0 | open it | 2/2 | 100.0% |" in table and "| 3 | turn it | 0/1 | 0.0% |" in table
    assert "| **all** | s | 2/3 | **66.7%** |" in table
    both = comparison_table({"mine": res, "random": dict(res, success_rate=0.0)}, "t")
    assert "| mine | 100.0% | 0.0% | **66.7%** |" in both and "| random | 100.0% | 0.0% | **0.0%** |" in both
    json_path, md_path = write_report(str(tmp_path), "r", res, table)
    assert json.load(open(json_path)) == res and open(md_path).read() == table

"""Suites, seeded initial states, variations, and the scripted expert's success rate."""

import jax
import numpy as np
import pytest

from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert, predicates, scene, suites, variations

N = 8


@pytest.fixture(scope="module")
def envs():
    return {s: sim_env.make_env(s, image_size=32) for s in suites.SUITES}


def test_suites_have_libero_sizes_horizons_and_distinct_instructions(envs):
    sizes = {s: len(suites.get_suite(s)) for s in suites.SUITES}
    assert sizes == {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
    assert {s: envs[s].max_steps() for s in suites.SUITES} == {
        "libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
    for s in suites.SUITES:
        texts = [t.instruction for t in suites.get_suite(s)]
        assert len(set(texts)) == len(texts), s
    assert all(len(t.goals) == 2 for t in suites.get_suite("libero_10"))
    # libero_goal: one fixed layout, so every task has the same objects and containers.
    goal = suites.get_suite("libero_goal")
    assert len({(t.objects, tuple(sorted(t.containers.items()))) for t in goal}) == 1


def test_initial_states_are_seeded_per_task_and_init_id(envs):
    env = envs["libero_spatial"]
    t = np.arange(N) % 3
    a = env.reset(jax.random.PRNGKey(0), t, np.arange(N))
    b = env.reset(jax.random.PRNGKey(123), t, np.arange(N))       # rng does not change fixed inits
    c = env.reset(jax.random.PRNGKey(0), t, np.arange(N) + 10)
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
    assert np.abs(np.asarray(a.data.qpos) - np.asarray(c.data.qpos)).max(axis=1).min() > 1e-3
    fresh = env.reset(jax.random.PRNGKey(5), t, -np.ones(N, int))   # init_id < 0: drawn from rng
    assert np.abs(np.asarray(fresh.data.qpos) - np.asarray(a.data.qpos)).max() > 1e-3
    with pytest.raises(ValueError, match="init_ids"):
        env.reset(jax.random.PRNGKey(0), t, np.full(N, 50))
    with pytest.raises(ValueError, match="task_ids"):
        env.reset(jax.random.PRNGKey(0), np.full(N, 10), np.zeros(N, int))


def _z(state, slot):
    return np.asarray(state.data.qpos)[:, scene.scene_index(scene.load_model()).object_qpos[slot] + 2]


def test_variations_move_the_scene_as_specified(envs):
    env = envs["libero_object"]
    t, i = np.arange(N), np.zeros(N, int)
    base = env.reset(jax.random.PRNGKey(0), t, i)
    basket = scene.MOCAP_BODIES.index("basket")
    for level, layers in variations.HEIGHT_LEVELS.items():
        s = env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "height", "level": level})
        np.testing.assert_allclose(np.asarray(s.data.mocap_pos)[:, basket, 2],
                                   suites.STAND_HEIGHT + layers * variations.LAYER, atol=1e-6)
    big = env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "scale", "level": "L2"})
    for w, task in enumerate(env.tasks[:N]):
        slot = task.target_object
        np.testing.assert_allclose(np.asarray(big.sizes)[w, slot], 1.4 * np.asarray(base.sizes)[w, slot], rtol=1e-6)
    bare = env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "support", "level": "removed"})
    for w, task in enumerate(env.tasks[:N]):
        drop = _z(base, task.mat_slot)[w] - _z(bare, task.mat_slot)[w]
        np.testing.assert_allclose(drop, 2 * scene.SceneSpec().mat_half[2], atol=1e-5)
    with pytest.raises(ValueError, match="stand"):
        envs["libero_goal"].reset(jax.random.PRNGKey(0), t % 10, i, variation={"kind": "height", "level": "H1"})
    with pytest.raises(ValueError, match="level"):
        env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "scale", "level": "XL"})


def _sample(suite):
    n = len(suites.get_suite(suite))
    tasks = np.linspace(0, n - 1, N).round().astype(int)
    return tasks, (7 * np.arange(N) + 3 * tasks + 1) % suites.NUM_INITS


@pytest.fixture(scope="module")
def expert_results(envs):
    out = {}
    for s in suites.SUITES:
        tasks, inits = _sample(s)
        out[s] = expert.run(envs[s], tasks, inits, jax.random.PRNGKey(7))
    return out


def test_expert_succeeds_on_at_least_95_percent_of_sampled_tasks(expert_results):
    rates = {s: float(r["success"].mean()) for s, r in expert_results.items()}
    total = np.mean([r["success"] for r in expert_results.values()])
    assert total >= 0.95, rates
    assert min(rates.values()) >= 7 / 8, rates


def test_expert_episodes_end_at_the_first_success_within_the_horizon(expert_results, envs):
    for s, r in expert_results.items():
        ok = r["success"]
        assert np.all(r["length"][ok] <= envs[s].max_steps())
        assert np.all(r["length"][ok] >= 10)        # nothing is solved by the initial state


@pytest.mark.parametrize("suite,variation", [
    ("libero_object", {"kind": "height", "level": "H1"}),
    ("libero_object", {"kind": "scale", "level": "S1"}),
])
def test_expert_adapts_to_geometric_variations(envs, suite, variation):
    tasks, inits = _sample(suite)
    r = expert.run(envs[suite], tasks, inits, jax.random.PRNGKey(3), variation=variation)
    assert r["success"].mean() >= 7 / 8


def test_goal_rows_name_known_predicates_and_entities():
    for task in suites.all_tasks():
        for pred, a, b in task.goals:
            assert pred in predicates.PRED and a in predicates.ENTITY
            assert b == "" or b in predicates.ENTITY

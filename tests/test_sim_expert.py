"""LIBERO's suites in MJX: task facts, scenes, seeded initial states, variations, the scripted expert."""

import gc
import weakref

import jax
import numpy as np
import pytest

from geovla_jax.sim import layout, scene, suites, variations
from geovla_jax.sim import env as sim_env
from geovla_jax.sim import expert
from geovla_jax.sim.tools import bddl

N = 8


@pytest.fixture(scope="module")
def envs():
    return {s: sim_env.make_env(s, image_size=32) for s in suites.SUITES}


def test_suites_are_libero_tasks_in_libero_order_with_its_horizons(envs):
    table = suites.load_table()
    for s in suites.SUITES:
        tasks = envs[s].tasks
        assert [t.instruction for t in tasks] == [r["instruction"] for r in table[s]]
        assert [t.goals for t in tasks] == [r["goal"] for r in table[s]]
    assert {s: envs[s].max_steps() for s in suites.SUITES} == {
        "libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
    for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        texts = [t.instruction for t in envs[s].tasks]
        assert len(set(texts)) == len(texts), s
    assert max(len(t.goals) for t in suites.all_tasks()) == suites.MAX_GOALS


def test_tasks_share_a_model_per_libero_scene_and_every_task_builds():
    scenes = suites.scenes()
    for s in ("libero_spatial", "libero_object", "libero_goal"):
        assert {t.scene for t in suites.get_suite(s)} == {s}          # one layout per suite
    for s in ("libero_10", "libero_90"):
        assert all(t.scene == bddl.scene_of(t.name, s) != s for t in suites.get_suite(s))
    assert {t.scene for t in suites.get_suite("libero_10")} <= {t.scene for t in suites.get_suite("libero_90")}
    for name, tasks in scenes.items():
        spec = layout.scene_spec(name)
        model = scene.load_model(spec)
        index = scene.scene_index(model, spec)
        tables = layout.task_tables(spec, index, tasks)
        assert tables.goal_is_goal.sum(1).tolist() == [len(t.goals) for t in tasks], name
        assert spec.slots == max(len(t.moved) for t in tasks) and model.nmocap == len(spec.objects) + 1


def test_expert_order_opens_before_filling_closes_after_and_moves_supports_first():
    goal3 = suites.get_suite("libero_goal")[3]                      # open the top drawer and put the bowl inside
    assert goal3.goals == [["in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"]]
    assert layout.expert_order(goal3) == [(("open", "wooden_cabinet_1_top_region"), False),
                                          (("in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"), True)]
    long3 = suites.get_suite("libero_10")[3]                        # put the bowl in the bottom drawer and close it
    assert [a[0] for a, _ in layout.expert_order(long3)] == ["in", "close"]
    assert long3.goals[0][0] == "close"                             # LIBERO lists the close first
    stack = suites.get_suite("libero_90")[63]                       # stack the left bowl on the right bowl, in the tray
    assert [a for a, _ in layout.expert_order(stack)] == [
        ("in", "akita_black_bowl_2", "wooden_tray_1_contain_region"), ("on", "akita_black_bowl_1", "akita_black_bowl_2")]


def _table_entities(env, task_ids):
    """(world, entity index, region ranges, yaw range) of every entity placed on a table region."""
    core = env.core
    names = [n for n, _ in core.spec.fixtures] + [n for n, _ in core.spec.objects]
    for w, t in enumerate(task_ids):
        task = env.tasks[t]
        for atom in task.init:
            r = task.regions.get(atom[2]) if atom[0] == "on" else None
            if r and r["ranges"]:
                yield w, names.index(atom[1]), np.array(r["ranges"][0]), np.array(r["yaw"] or (0.0, 0.0))


def test_initial_states_are_seeded_and_sampled_in_the_bddl_regions(envs):
    env = envs["libero_goal"]
    t = np.arange(N)
    a = env.reset(jax.random.PRNGKey(0), t, np.arange(N))
    b = env.reset(jax.random.PRNGKey(123), t, np.arange(N))       # rng does not change fixed inits
    c = env.reset(jax.random.PRNGKey(0), t, np.arange(N) + 10)
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
    np.testing.assert_array_equal(np.asarray(a.data.mocap_pos), np.asarray(b.data.mocap_pos))
    assert np.abs(np.asarray(a.data.mocap_pos) - np.asarray(c.data.mocap_pos)).max(axis=(1, 2)).min() > 1e-3
    fresh = env.reset(jax.random.PRNGKey(5), t, -np.ones(N, int))   # init_id < 0: drawn from rng
    assert np.abs(np.asarray(fresh.data.mocap_pos) - np.asarray(a.data.mocap_pos)).max() > 1e-3
    with pytest.raises(ValueError, match="init_ids"):
        env.reset(jax.random.PRNGKey(0), t, np.full(N, 50))
    with pytest.raises(ValueError, match="task_ids"):
        env.reset(jax.random.PRNGKey(0), np.full(N, 10), np.zeros(N, int))
    with pytest.raises(ValueError, match="one scene"):
        envs["libero_90"].reset(jax.random.PRNGKey(0), np.arange(N) * 10, np.zeros(N, int))
    # Every entity on a table region lies inside its BDDL ranges with its yaw in range; none overlap.
    xpos, xquat = np.asarray(a.data.xpos), np.asarray(a.data.xquat)
    idx = env.core.index
    bodies = np.concatenate([idx.fixture_body, idx.object_body])
    placed = {}
    for w, e, (x0, y0, x1, y1), (ylo, yhi) in _table_entities(env, t):
        p, q = xpos[w, bodies[e]], xquat[w, bodies[e]]
        if p[2] < -0.5:                                             # an object riding in the slot
            p = np.asarray(a.data.qpos)[w, idx.slot_qpos[0]:idx.slot_qpos[0] + 3]
            q = np.asarray(a.data.qpos)[w, idx.slot_qpos[0] + 3:idx.slot_qpos[0] + 7]
        assert x0 - 1e-6 <= p[0] <= x1 + 1e-6 and y0 - 1e-6 <= p[1] <= y1 + 1e-6, (w, e, p)
        yaw = 2 * np.arctan2(q[3], q[0])
        assert min(abs(yaw - ylo), abs(yaw - yhi), abs(yaw - ylo - 2 * np.pi), abs(yaw - yhi + 2 * np.pi)) < 1e-4 or \
            ylo - 1e-4 <= yaw <= yhi + 1e-4, (w, e, yaw)
        placed.setdefault(w, []).append((p[:2], np.asarray(a.task.ent_half)[w, e], yaw))
    for items in placed.values():
        for i in range(len(items)):
            for j in range(i):
                (pi, hi, yi), (pj, hj, yj) = items[i], items[j]
                reach = [abs(np.cos(y)) * h[0] + abs(np.sin(y)) * h[1] for y, h in ((yi, hi), (yj, hj))]
                reach_y = [abs(np.sin(y)) * h[0] + abs(np.cos(y)) * h[1] for y, h in ((yi, hi), (yj, hj))]
                assert abs(pi[0] - pj[0]) >= sum(reach) or abs(pi[1] - pj[1]) >= sum(reach_y)


def test_variations_move_the_scene_as_specified(envs):
    env = envs["libero_object"]
    t, i = np.arange(N), np.zeros(N, int)
    base = env.reset(jax.random.PRNGKey(0), t, i)
    basket = env.core.index.object_mocap[[n for n, _ in env.core.spec.objects].index("basket_1")]
    for level, layers in variations.HEIGHT_LEVELS.items():
        s = env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "height", "level": level})
        np.testing.assert_allclose(np.asarray(s.data.mocap_pos)[:, basket, 2] - np.asarray(base.data.mocap_pos)[:, basket, 2],
                                   layers * variations.LAYER, atol=1e-6)
        stand_z = np.asarray(s.data.mocap_pos)[:, env.core.index.stand_mocap, 2]
        np.testing.assert_allclose(stand_z, layers * variations.LAYER / 2 if layers else scene.HIDDEN_Z, atol=1e-6)
    big = env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "scale", "level": "L2"})
    slot_geoms = env.core.index.slot_geoms.size
    np.testing.assert_allclose(np.asarray(big.model.geom_size)[:, :slot_geoms],
                               1.4 * np.asarray(base.model.geom_size)[:, :slot_geoms], rtol=1e-6)
    spatial = envs["libero_spatial"]                               # task 3: the bowl starts on the cookie box
    on_box = spatial.reset(jax.random.PRNGKey(0), np.full(N, 3), i)
    bare = spatial.reset(jax.random.PRNGKey(0), np.full(N, 3), i, variation={"kind": "support", "level": "removed"})
    slot = spatial.core.index.slot_qpos[0]
    cookies = spatial.core.index.object_mocap[[n for n, _ in spatial.core.spec.objects].index("cookies_1")]
    np.testing.assert_allclose(np.asarray(on_box.data.qpos)[:, slot + 2], 0.04 + 1e-4, atol=1e-5)   # box top
    np.testing.assert_allclose(np.asarray(bare.data.qpos)[:, slot + 2], 1e-4, atol=1e-5)            # the table
    assert (np.asarray(bare.data.mocap_pos)[:, cookies, 2] == scene.HIDDEN_Z).all()
    assert [i for i, task in enumerate(spatial.tasks) if variations.applicable(task, "support")] == [3, 5]
    with pytest.raises(ValueError, match="puts nothing into an object"):
        envs["libero_goal"].reset(jax.random.PRNGKey(0), t % 10, i, variation={"kind": "height", "level": "H1"})
    with pytest.raises(ValueError, match="level"):
        env.reset(jax.random.PRNGKey(0), t, i, variation={"kind": "scale", "level": "XL"})


# Representative scenes: LIBERO-Goal's (drawers, knob, rack, plate, bowl), LIBERO-Object's (basket,
# groceries) and KITCHEN_SCENE6 (the microwave's door, a place reached from the front, two stages).
SAMPLES = {"libero_goal": [0, 2, 3, 5, 6, 7, 8, 9], "libero_object": [0, 1, 2, 3, 4, 6, 7, 9],
           "libero_10": [9] * 4}
MAX_TEST_STEPS = 220


@pytest.fixture(scope="module")
def expert_results(envs):
    out = {}
    for s, tasks in SAMPLES.items():
        tasks = np.array((tasks * N)[:N])
        inits = (7 * np.arange(N) + 3 * tasks + 1) % suites.NUM_INITS
        out[s] = expert.run(envs[s], tasks, inits, jax.random.PRNGKey(7), max_steps=MAX_TEST_STEPS)
    out["libero_90_k6"] = expert.run(envs["libero_90"], np.array([33, 34] * 4), np.arange(N), jax.random.PRNGKey(8),
                                     max_steps=MAX_TEST_STEPS)
    return out


@pytest.mark.slow
def test_expert_solves_sampled_tasks_of_representative_scenes(expert_results):
    rates = {s: float(r["success"].mean()) for s, r in expert_results.items()}
    assert min(rates.values()) >= 7 / 8, rates
    assert np.mean([r["success"] for r in expert_results.values()]) >= 0.95, rates


@pytest.mark.slow   # shares the slow test's module fixture
def test_expert_episodes_end_at_the_first_success_within_the_horizon(expert_results):
    for s, r in expert_results.items():
        ok = r["success"]
        assert np.all(r["length"][ok] <= MAX_TEST_STEPS)
        assert np.all(r["length"][ok] >= 10)        # nothing is solved by the initial state


@pytest.mark.parametrize("variation", [{"kind": "height", "level": "H2"}, {"kind": "scale", "level": "S1"}])
def test_expert_adapts_to_geometric_variations(envs, variation):
    tasks = np.array(SAMPLES["libero_object"])
    r = expert.run(envs["libero_object"], tasks, np.arange(N), jax.random.PRNGKey(3), variation=variation,
                   max_steps=MAX_TEST_STEPS)
    assert r["success"].mean() >= 7 / 8


def test_the_experts_policy_is_built_once_per_scene_and_does_not_keep_the_scene_alive():
    core = sim_env.get_core.__wrapped__("libero_goal", 32)        # a compiled scene outside get_core's cache
    act = expert.policy(core)
    assert expert.policy(core, 1.0) is act and expert.policy(core, noise_scale=1.0) is act
    assert expert.policy(core, 0.5) is not act and core in expert.policy.entries
    scene = weakref.ref(core)
    del core
    gc.collect()
    assert scene() is None, "a cached policy keeps its evicted scene's compiled code alive"

"""GeoVLAPolicy: checkpoint round-trip, action contract, determinism, masking, resizing, strategies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# Non-trivial statistics so un-normalisation is visible: per-dimension bounds, gripper open 0 / close 1.
STATS = {"demo": {"action": {"q01": [-0.1, -0.2, -0.3, -0.4, -0.5, -0.6, 0.0],
                             "q99": [0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.0]},
                  "gripper": {"open": 0.0, "close": 1.0}}}


def _observation(b=3, size=32, seed=0):
    """A tabletop-like RGB-D frame: a plane 0.8 m in front of a camera, the ee 0.3 m before it."""
    rng = np.random.default_rng(seed)
    k = np.array([[30.0, 0, (size - 1) / 2], [0, 30.0, (size - 1) / 2], [0, 0, 1]], np.float32)
    return {
        "image": rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8),
        "depth": np.full((b, size, size), 0.8, np.float32) + rng.uniform(0, 0.05, (b, size, size)).astype(np.float32),
        "camera_intrinsics": np.broadcast_to(k, (b, 3, 3)).copy(),
        "camera_extrinsics": np.broadcast_to(np.eye(4, dtype=np.float32), (b, 4, 4)).copy(),
        "state": np.concatenate([np.tile([0.0, 0.0, 0.5], (b, 1)), rng.uniform(-0.2, 0.2, (b, 3)),
                                 np.full((b, 2), 0.04)], 1).astype(np.float32),
        "instruction": [f"open the drawer {i}" for i in range(b)],
    }


@pytest.fixture(scope="module")
def saved(tmp_path_factory, tiny_config, tiny_model):
    """(checkpoint dir, saved TrainState) of the session's tiny model, as train.py writes it."""
    from geovla_jax import checkpoints
    from geovla_jax.training.optimizer import make_optimizer
    from geovla_jax.training.state import TrainState

    params = tiny_model[1]
    zero = jnp.zeros((), jnp.int32)
    state = TrainState(step=zero + 3, params=params, opt_state=make_optimizer(tiny_config, params).init(params),
                       rng=jax.random.PRNGKey(0), nonfinite_steps=zero, nonfinite_total=zero)
    workdir = str(tmp_path_factory.mktemp("policy_ckpt"))
    config = tiny_config.copy_and_resolve_references()
    with config.unlocked():      # a field of checkpoints written before the one batch form: ignored
        config.data.points_in_pipeline = True
    ckpt = checkpoints.Checkpointer(workdir, config)
    ckpt.save(3, state, STATS, force=True)
    ckpt.close()
    return workdir, state


@pytest.fixture(scope="module")
def policy(saved):
    from geovla_jax.serving.policy import GeoVLAPolicy
    return GeoVLAPolicy.load(saved[0])


def test_load_restores_exactly_the_saved_params_and_statistics(saved, policy):
    from geovla_jax.serving.inference_form import inference_params

    _, state = saved
    expected = inference_params(policy.config, state.params)   # the policy keeps the inference form
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), policy.params, expected)
    assert jax.tree.structure(policy.params) == jax.tree.structure(expected)
    assert all(jax.tree.leaves(same))
    assert policy.stats["action"]["q99"] == STATS["demo"]["action"]["q99"]
    assert policy.config.model.chunk == 16 and policy.num_steps == 10 and policy.cfg_scale == 1.5
    assert policy.config.data.points_in_pipeline     # an old checkpoint's config loads (and acts: below)


@pytest.fixture(scope="module")
def reference(tiny_config, tiny_model):
    """reference(dtype) -> the training form's `act` on the trained float32 params: scanned, remat'd
    layers, unfused projections, an explicit key mask, a fori DDIM loop (the policy's path before its
    inference form), fed the batch `_act_device` builds; jitted (inputs, key) -> raw actions."""
    from geovla_jax.shared import transforms
    from geovla_jax.data import normalization
    from geovla_jax.models.geovla import GeoVLA, inference_modes, sample_actions
    from geovla_jax.serving.observation import OBSERVATION_KEYS

    stats = normalization.dataset_stats(STATS["demo"])

    def make(dtype):
        config = tiny_config.copy_and_resolve_references()
        config.model.update(compute_dtype=dtype, attention="xla")
        config.model.inference.ddim_loop = "fori"
        model = GeoVLA(config.model)

        @jax.jit
        def run(inputs, key):
            raw = transforms.raw_inputs(config, *(inputs[k] for k in OBSERVATION_KEYS),
                                        ee_rot_format=config.data.features.ee_rot_format)
            batch = dict(transforms.model_inputs(raw, config), input_ids=inputs["input_ids"],
                         attention_mask=inputs["attention_mask"])
            modes = inference_modes(config, batch["image"].shape[0])
            actions = sample_actions(model, tiny_model[1], batch, key, config, modes=modes)
            return normalization.unnormalize_actions(actions, stats)
        return config, run

    return make


def test_inference_form_acts_like_the_training_form_with_the_same_keys(policy, reference, tiny_model):
    from geovla_jax.serving.policy import GeoVLAPolicy

    _, run = reference("float32")
    obs = _observation()
    want = run(policy.prepare(obs, seed=7), jax.random.PRNGKey(7))
    np.testing.assert_allclose(policy.act(obs, seed=7), want, atol=1e-5)
    # without a seed, call i of a policy built with seed s draws fold_in(PRNGKey(s), i)
    fresh = GeoVLAPolicy(policy.config, tiny_model[1], STATS, seed=3)
    inputs = fresh.prepare(obs, seed=0)
    for i in range(2):
        np.testing.assert_allclose(fresh.act(obs), run(inputs, jax.random.fold_in(jax.random.PRNGKey(3), i)),
                                   atol=1e-5)


def test_bf16_policy_casts_weights_once_and_tracks_the_bf16_training_form(reference, tiny_model):
    from geovla_jax.serving.policy import GeoVLAPolicy

    config, run = reference("bfloat16")
    policy = GeoVLAPolicy(config, tiny_model[1], STATS)
    kinds = {}
    for path, x in jax.tree_util.tree_leaves_with_path(policy.params):
        name = jax.tree_util.keystr(path)
        kind = ("bias/scale" if name.endswith(("bias']", "scale']")) else
                "eps head" if "'action_expert']['head'" in name else "weights")
        kinds.setdefault(kind, set()).add(str(x.dtype))
    assert kinds == {"bias/scale": {"float32"}, "eps head": {"float32"}, "weights": {"bfloat16"}}, kinds
    obs = _observation()
    got, want = policy.act(obs, seed=7), np.asarray(run(policy.prepare(obs, seed=7), jax.random.PRNGKey(7)))
    span = np.array(STATS["demo"]["action"]["q99"]) - np.array(STATS["demo"]["action"]["q01"])
    err = np.abs(got - want)[..., :6] / span[:6]
    assert err.mean() < 0.002 and err.max() < 0.02   # measured 0.0002 and 0.005: a few bf16 ulps


def test_actions_are_chunks_within_the_dataset_bounds_with_binary_gripper(policy):
    actions = policy.act(_observation(), seed=0)
    assert actions.shape == (3, 16, 7) and actions.dtype == np.float32
    lo, hi = np.array(STATS["demo"]["action"]["q01"]), np.array(STATS["demo"]["action"]["q99"])
    assert np.all(actions[..., :6] >= lo[:6] - 1e-6) and np.all(actions[..., :6] <= hi[:6] + 1e-6)
    assert set(np.unique(actions[..., 6])) <= {0.0, 1.0}
    assert np.unique(actions[..., :6]).size > 10     # not collapsed onto the bounds


def test_same_seed_same_actions_other_seed_other_actions(policy):
    obs = _observation()
    a, b, c = policy.act(obs, seed=5), policy.act(obs, seed=5), policy.act(obs, seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_a_row_does_not_depend_on_the_other_rows_of_its_batch(policy):
    obs = _observation(b=3)
    full = policy.act(obs, seed=2)
    other = dict(obs, image=obs["image"].copy(), depth=obs["depth"].copy())
    other["image"][[0, 2]] = 255 - other["image"][[0, 2]]
    other["depth"][[0, 2]] += 0.2
    changed = policy.act(other, seed=2)          # same seed and batch size: the same noise per row
    np.testing.assert_allclose(changed[1], full[1], atol=1e-5)
    assert not np.allclose(changed[0], full[0])


def test_bad_depth_is_masked_like_missing_depth_and_never_nan(policy):
    obs = _observation()
    holes = np.zeros(obs["depth"].shape, bool)
    holes[:, ::3, ::2] = True
    nan_obs = dict(obs, depth=np.where(holes, np.nan, obs["depth"]).astype(np.float32))
    inf_obs = dict(obs, depth=np.where(holes, np.inf, obs["depth"]).astype(np.float32))
    zero_obs = dict(obs, depth=np.where(holes, 0.0, obs["depth"]).astype(np.float32))
    ref = policy.act(zero_obs, seed=1)
    for bad in (nan_obs, inf_obs):
        got = policy.act(bad, seed=1)
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, ref, atol=1e-6)
    all_nan = dict(obs, depth=np.full_like(obs["depth"], np.nan))
    assert np.isfinite(policy.act(all_nan, seed=1)).all()


def test_images_at_another_resolution_are_resized_to_the_model_size(policy):
    obs = _observation(size=32)
    colour = np.array([40, 160, 220], np.uint8)
    small = dict(obs, image=np.broadcast_to(colour, (3, 32, 32, 3)).copy())
    large = dict(obs, image=np.broadcast_to(colour, (3, 80, 48, 3)).copy())   # resizing keeps a flat colour
    np.testing.assert_allclose(policy.act(large, seed=4), policy.act(small, seed=4), atol=1e-5)
    assert not np.allclose(policy.act(dict(small, image=255 - small["image"]), seed=4), policy.act(small, seed=4))


def test_state_vector_and_separate_ee_fields_give_the_same_actions(policy):
    from geovla_jax.shared.transforms import rotation_matrix

    obs = _observation()
    split = {k: v for k, v in obs.items() if k != "state"}
    split["ee_pos"] = obs["state"][:, :3]
    split["ee_rot"] = obs["state"][:, 3:6]
    as_matrix = dict(split, ee_rot=np.asarray(rotation_matrix(obs["state"][:, 3:6], "euler_xyz")))
    ref = policy.act(obs, seed=3)
    np.testing.assert_allclose(policy.act(split, seed=3), ref, atol=1e-6)
    np.testing.assert_allclose(policy.act(as_matrix, seed=3), ref, atol=1e-6)


@pytest.mark.parametrize("edit, message", [
    (lambda o: o.pop("depth"), "missing ['depth']"),
    (lambda o: o.pop("state"), "state (or ee_pos and ee_rot)"),
    (lambda o: o.update(image=o["image"].astype(np.float32)), "'image'] must be uint8"),
    (lambda o: o.update(image=o["image"][..., :2]), "'image'] must be [B, H, W, 3]"),
    (lambda o: o.update(camera_intrinsics=o["camera_intrinsics"][:, :2]), "'camera_intrinsics'] must have shape"),
    (lambda o: o.update(depth=o["depth"][:2]), "'depth'] must be [B=3"),
    (lambda o: o.update(state=o["state"][:, :4]), "'state'] must be [B=3, >=6]"),
    (lambda o: o.update(instruction=["a", "b"]), "2 strings for B=3"),
    (lambda o: o["camera_extrinsics"].__setitem__((0, 0, 3), np.nan), "'camera_extrinsics'] has non-finite"),
])
def test_bad_observations_fail_naming_the_key(policy, edit, message):
    from geovla_jax.shared.errors import ObservationError

    obs = _observation()
    edit(obs)
    with pytest.raises(ObservationError) as err:
        policy.prepare(obs)
    assert message in str(err.value)


# ---------------------------------------------------------------- execution strategies

def test_open_loop_executes_k_actions_of_each_chunk_then_requeries():
    from geovla_jax.serving.strategies import OpenLoop

    chunks = [np.arange(16, dtype=np.float32)[None, :, None] * np.ones((2, 1, 7)) + 100 * i for i in range(4)]
    calls = []

    def query():
        calls.append(1)
        return chunks[len(calls) - 1]

    strategy = OpenLoop(k=5)
    executed = np.stack([strategy(query) for _ in range(12)])      # [12, 2, 7]
    assert len(calls) == 3
    np.testing.assert_array_equal(executed[:, 0, 0], [0, 1, 2, 3, 4, 100, 101, 102, 103, 104, 200, 201])
    # As blocks (what the evaluation scans): one query each, the same actions in the same order.
    calls.clear()
    strategy = OpenLoop(k=5)
    blocks = [strategy.block(query) for _ in range(3)]
    assert len(calls) == 3 and [b.shape for b in blocks] == [(2, 5, 7)] * 3
    np.testing.assert_array_equal(np.concatenate(blocks, 1)[0, :12, 0], executed[:, 0, 0])
    assert OpenLoop(k=40).block(lambda: chunks[0]).shape == (2, 16, 7)          # never past the chunk
    # needs_query says beforehand which call queries (a driver of several strategies batches those)
    calls.clear()
    strategy, said = OpenLoop(k=5), []
    for _ in range(12):
        said.append(strategy.needs_query())
        before = len(calls)
        strategy(query)
        assert said[-1] == (len(calls) > before)
    assert said == [True, False, False, False, False] * 2 + [True, False]


def test_ensemble_weights_worked_example():
    from geovla_jax.serving.strategies import ensemble_weights

    # Candidates: older (0, 1), older (-1, 0), newest (2, 0) -> cosines to the newest 0, -1, 1.
    cand = np.array([[[0.0, 1.0], [-1.0, 0.0], [2.0, 0.0]]])
    w = ensemble_weights(cand, alpha=0.1)
    e = np.exp([0.0, -0.1, 0.1])
    np.testing.assert_allclose(w[0], e / e.sum(), rtol=1e-12)
    np.testing.assert_allclose(w.sum(1), 1.0)
    np.testing.assert_allclose(ensemble_weights(cand, alpha=0.0)[0], [1 / 3] * 3)


def test_adaptive_ensemble_averages_this_steps_predictions_of_the_last_k_chunks():
    from geovla_jax.serving.strategies import AdaptiveEnsemble, ensemble_weights

    rng = np.random.default_rng(0)
    chunks = [rng.normal(size=(2, 16, 7)) for _ in range(6)]
    it = iter(chunks)
    strategy = AdaptiveEnsemble(horizon=3, alpha=0.1)
    executed = [strategy(lambda: next(it)) for _ in range(6)]
    np.testing.assert_allclose(executed[0], chunks[0][:, 0], rtol=1e-6)      # one prediction: itself
    again, it2 = AdaptiveEnsemble(horizon=3, alpha=0.1), iter(chunks)
    blocks = [again.block(lambda: next(it2)) for _ in range(6)]                  # one step per block
    np.testing.assert_allclose(np.concatenate(blocks, 1), np.stack(executed, 1), rtol=1e-6)
    # Step 4: chunks 2, 3, 4 predicted it at their indices 2, 1, 0 (horizon 3 drops chunks 0, 1).
    cand = np.stack([chunks[2][:, 2], chunks[3][:, 1], chunks[4][:, 0]], axis=1)
    w = ensemble_weights(cand, 0.1)
    np.testing.assert_allclose(executed[4], (w[..., None] * cand).sum(1), rtol=1e-6)
    ref = cand[:, -1]
    cos = (cand * ref[:, None]).sum(-1) / (np.linalg.norm(cand, axis=-1) * np.linalg.norm(ref, axis=-1)[:, None])
    np.testing.assert_allclose(w, np.exp(0.1 * cos) / np.exp(0.1 * cos).sum(1, keepdims=True), rtol=1e-6)


def test_a_checkpoint_of_another_model_is_refused_naming_the_missing_params(saved, tiny_config):
    from geovla_jax import checkpoints
    from geovla_jax.checkpoints.orbax_store import CheckpointError
    from geovla_jax.checkpoints.orbax_store import restore_params

    config, _, manager, step = checkpoints.load_for_inference(saved[0])
    other = config.copy_and_resolve_references()
    other.model.dit.depth = config.model.dit.depth + 1
    try:
        with pytest.raises(CheckpointError, match=r"lacks \d+ params .*action_expert"):
            restore_params(manager, step, other)
    finally:
        manager.close()


def test_model_state_is_read_from_the_configured_observation_fields(tiny_config):
    from geovla_jax.serving.observation import ObservationError, model_state

    config = tiny_config.copy_and_resolve_references()
    config.model.state_dim = 5
    config.data.features.model_state = ("steps/observation/state[0:3]", "steps/observation/gripper")
    obs = {"image": np.zeros((2, 4, 4, 3), np.uint8), "state": np.arange(16, dtype=np.float32).reshape(2, 8),
           "gripper": np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)}
    np.testing.assert_array_equal(model_state(obs, config), [[0, 1, 2, 1, 2], [8, 9, 10, 3, 4]])
    np.testing.assert_array_equal(model_state(dict(obs, model_state=np.ones((2, 5))), config), np.ones((2, 5)))
    with pytest.raises(ObservationError, match="'gripper'"):
        model_state({k: v for k, v in obs.items() if k != "gripper"}, config)
    config.model.state_dim = 4
    with pytest.raises(ObservationError, match="has 5 dims, config.model.state_dim is 4"):
        model_state(obs, config)

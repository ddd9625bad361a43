"""Generated expert datasets round-trip: TFDS holds exactly what the env produced, and the loader reads it."""

import jax
import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from geovla_jax.shared.batch import check_batch  # noqa: E402
from geovla_jax.data import train_batches  # noqa: E402
from geovla_jax.sim import env as sim_env  # noqa: E402
from geovla_jax.sim import expert  # noqa: E402
from geovla_jax.sim.tools import generate  # noqa: E402
from geovla_jax.shared.transforms import model_inputs  # noqa: E402

SUITE, TASKS, N, SIZE = "libero_goal", (0, 7), 8, 32


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("simdata"))
    result = generate.generate(SUITE, 1, root, name="sim_rt", image_size=SIZE, batch=N, seed=0,
                               task_ids=list(TASKS), image_encoding="png", progress=False)
    return root, result


def test_generator_writes_every_successful_episode(written):
    root, result = written
    assert result["attempted"] == len(TASKS)
    assert result["written"] == len(TASKS)          # the expert solves both; only successes are written
    builder = tfds.builder_from_directory(result["path"])
    assert builder.info.splits["train"].num_examples == len(TASKS)


def test_dataset_holds_exactly_the_rollout_the_environment_produced(written):
    root, result = written
    env = sim_env.make_env(SUITE, image_size=SIZE)
    t_run = np.array(list(TASKS) + [TASKS[-1]] * (N - len(TASKS)))    # the generator's padded batch 0
    out = expert.run(env, t_run, np.zeros(N, int), jax.random.fold_in(jax.random.PRNGKey(0), 0), observe=True)
    episodes = list(tfds.builder_from_directory(result["path"]).as_dataset(split="train"))
    assert len(episodes) == len(TASKS)
    for w, ep in enumerate(episodes):
        meta = {k: v.numpy() for k, v in ep["episode_metadata"].items()}
        assert (int(meta["task_id"]), int(meta["init_id"]), meta["suite"].decode(), bool(meta["success"])) == (
            TASKS[w], 0, SUITE, True)
        steps = list(tfds.as_numpy(ep["steps"]))
        length = int(out["length"][w])
        assert len(steps) == length
        for t in (0, length // 2, length - 1):
            s = steps[t]
            o = out["observations"][t]
            np.testing.assert_array_equal(s["observation"]["image"], o["image"][w])
            np.testing.assert_array_equal(s["observation"]["depth"], o["depth"][w])
            np.testing.assert_array_equal(s["observation"]["state"], o["state"][w])
            np.testing.assert_array_equal(s["observation"]["camera_extrinsics"], o["camera_extrinsics"][w])
            np.testing.assert_array_equal(s["action"], out["actions"][t, w])
            assert s["language_instruction"].decode() == env.tasks[TASKS[w]].instruction
        assert steps[0]["is_first"] and steps[-1]["is_last"] and steps[-1]["is_terminal"]
        assert not any(s["is_last"] for s in steps[:-1])


def test_loader_reads_the_generated_dataset_into_model_batches(written):
    from geovla_jax.configs import libero

    root, result = written
    config = libero.get_config("tiny")
    config.data.source = "rlds"
    config.data.data_dir = root
    config.data.datasets = (("sim_rt", 1.0),)
    config.train.global_batch = 8
    config.data.shuffle_buffer = 16
    batches = list(train_batches.make_train_iterator(config, seed=0, epochs=1, shuffle=False, with_frame_ids=True))
    total = sum(len(b["frame_id"]) for b in batches)
    lengths = [tfds.builder_from_directory(result["path"]).info.splits["train"].num_examples]
    assert lengths == [len(TASKS)]
    episodes = list(tfds.builder_from_directory(result["path"]).as_dataset(split="train"))
    assert total == sum(int(e["steps"].cardinality()) for e in episodes)
    for b in batches[:-1]:
        check_batch(b, config)
        b = model_inputs(b, config)                    # the train step's point map
        assert np.isfinite(b["points"]).all() and b["point_valid"].mean() > 0.3

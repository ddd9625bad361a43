"""Policy server over loopback HTTP: the client gets exactly the in-process actions; errors name the key."""

import threading

import numpy as np
import pytest

STATS = {"action": {"q01": [-0.5] * 6 + [-1.0], "q99": [0.5] * 6 + [1.0]}, "gripper": {"open": -1.0, "close": 1.0}}


def _observation(b=2, size=32, seed=0):
    rng = np.random.default_rng(seed)
    k = np.array([[30.0, 0, 15.5], [0, 30.0, 15.5], [0, 0, 1]], np.float32)
    return {"image": rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8),
            "depth": rng.uniform(0.5, 1.0, (b, size, size)).astype(np.float32),
            "camera_intrinsics": np.broadcast_to(k, (b, 3, 3)).copy(),
            "camera_extrinsics": np.broadcast_to(np.eye(4, dtype=np.float32), (b, 4, 4)).copy(),
            "state": rng.uniform(-0.2, 0.2, (b, 8)).astype(np.float32),
            "instruction": ["turn on the stove", "open the drawer"][:b]}


@pytest.fixture(scope="module")
def served(tiny_config, tiny_model):
    from geovla_jax.serving.client import PolicyClient
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.server import make_server

    policy = GeoVLAPolicy(tiny_config, tiny_model[1], STATS)
    server = make_server(policy, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    host, port = server.server_address[:2]
    yield policy, PolicyClient(f"http://{host}:{port}"), host
    server.shutdown()
    server.server_close()
    thread.join()


def test_server_binds_loopback_and_returns_the_in_process_actions(served):
    policy, client, host = served
    assert host == "127.0.0.1"
    obs = _observation()
    remote = client.act(obs, seed=7)
    assert remote.dtype == np.float32 and remote.shape == (2, 16, 7)
    np.testing.assert_array_equal(remote, policy.act(obs, seed=7))
    assert not np.array_equal(client.act(obs, seed=8), remote)


def test_metadata_describes_the_served_model(served):
    _, client, _ = served
    assert client.metadata() == {"chunk": 16, "action_dim": 7, "image_size": 32, "point_map_size": 64,
                                 "variant": "tiny", "num_inference_steps": 10, "cfg_scale": 1.5}


def test_a_bad_observation_is_a_400_naming_the_key_and_the_server_keeps_serving(served):
    from geovla_jax.serving.client import ServerError

    _, client, _ = served
    obs = _observation()
    del obs["camera_intrinsics"]
    with pytest.raises(ServerError, match=r"HTTP 400: observation is missing \['camera_intrinsics'\]"):
        client.act(obs)
    assert client.act(_observation(), seed=1).shape == (2, 16, 7)


def test_npz_wire_format_round_trips_without_pickle():
    from geovla_jax.serving.client import decode_npz, encode_npz

    obs = _observation()
    back = decode_npz(encode_npz(obs))
    assert back["instruction"] == obs["instruction"]
    for k in ("image", "depth", "state"):
        np.testing.assert_array_equal(back[k], obs[k])
        assert back[k].dtype == obs[k].dtype
    with pytest.raises(TypeError, match="'bad' has dtype object"):
        encode_npz({"bad": np.array([{}, 1], dtype=object)})

"""The policy server (`python -m geovla_jax.serve`, a real subprocess on 127.0.0.1) under load and bad
requests: 8 clients x 200 requests with 0 errors and every reply its own request's; each bad request gets
a clear 4xx (or a closed connection) and the server keeps serving the others. Speed is not asserted
(bench/serve_load.py prints the figures that BENCHMARKS.md reports)."""

import io
import json
import socket
import threading
import time

import numpy as np
import pytest
from serve_load import answers, observation, run_load, start_server, write_tiny_checkpoint

from geovla_jax.serving.client import PolicyClient, ServerError, encode_npz
from geovla_jax.serving.server import MAX_BODY

TIMEOUT_S = 2.0          # the server's --request_timeout_s here: a stalled client is cut off quickly
CONNECTIONS = 12         # its --max_connections: room for the 8 load clients


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_config, tiny_model):
    checkpoint = write_tiny_checkpoint(str(tmp_path_factory.mktemp("served")), tiny_config, tiny_model[1])
    proc, url = start_server(checkpoint, f"--request_timeout_s={TIMEOUT_S}", f"--max_connections={CONNECTIONS}")
    try:
        yield url, answers(url, pool=8)     # each request made alone: what the loaded server must answer
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def _address(url):
    host, port = url.split("//")[1].split(":")
    return host, int(port)


def _raw(url, data: bytes, read=True):
    """Send bytes on a fresh connection; (status code or None if the server closed it, body)."""
    with socket.create_connection(_address(url), timeout=30) as s:
        s.sendall(data)
        if not read:
            return None, b""
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    if not reply:
        return None, b""
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


def _post(body: bytes, length=None) -> bytes:
    size = len(body) if length is None else length
    return b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % size + body


def _still_serving(url, expected):
    np.testing.assert_allclose(PolicyClient(url).act(observation(3), seed=3), expected[3], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_eight_clients_two_hundred_requests_each_get_their_own_replies(server):
    url, expected = server
    result = run_load(url, clients=8, requests=200, expected=expected, pool=len(expected))
    assert result["errors"] == [] and result["mismatches"] == []
    assert result["requests"] == 1600
    assert len({a.tobytes() for a in expected.values()}) == len(expected)   # a mix-up would show
    print(json.dumps({k: result[k] for k in ("p50_ms", "p99_ms", "requests_per_s")}))


def _obs_with(**changes):
    obs = observation(0)
    obs.update(changes)
    return {k: v for k, v in obs.items() if v is not None}


@pytest.mark.parametrize("payload, code, message", [
    (b"PK\x03\x04 this is not a zip archive", 400, "not a readable .npz archive"),
    (encode_npz(_obs_with(depth=None)), 400, r"observation is missing \['depth'\]"),
    (encode_npz(_obs_with(camera_intrinsics=np.eye(4, dtype=np.float32)[None])), 400,
     r"observation\['camera_intrinsics'\] must have shape \(1, 3, 3\), got \(1, 4, 4\)"),
    (encode_npz(_obs_with(image=np.zeros((1, 32, 32, 3), np.float32))), 400, "must be uint8, got float32"),
    (encode_npz(_obs_with(depth=np.array([["a", "b"]]))), 400, r"observation\['depth'\] must be numeric, got dtype <U1"),
    (encode_npz(_obs_with(instruction=np.zeros(1))), 400, r"'instruction'\] must be a str or B strings"),
    (encode_npz(dict(observation(0), seed=np.arange(2))), 400, "'seed' must be one 32-bit integer"),
    (encode_npz(dict(observation(0), seed=np.int64(2**40))), 400, "'seed' must be one 32-bit integer"),
], ids=["malformed-npz", "missing-key", "wrong-shape", "wrong-dtype", "strings-for-numbers", "numbers-for-text",
        "seed-array", "seed-range"])
def test_a_bad_request_gets_a_4xx_naming_the_fault_and_the_server_keeps_serving(server, payload, code, message):
    import re
    url, expected = server
    status, body = _raw(url, _post(payload))
    assert status == code and re.search(message, json.loads(body)["error"]), body
    _still_serving(url, expected)


def test_an_oversized_or_unsized_body_is_refused_before_it_is_read(server):
    url, expected = server
    status, body = _raw(url, _post(b"", length=MAX_BODY + 1))      # nothing but the header is sent
    assert status == 413 and f"limit of {MAX_BODY} bytes" in json.loads(body)["error"]
    status, body = _raw(url, b"POST /act HTTP/1.1\r\nHost: x\r\n\r\n")
    assert status == 411 and "Content-Length" in json.loads(body)["error"]
    status, body = _raw(url, b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: lots\r\n\r\n")
    assert status == 400 and "'lots' is not a number" in json.loads(body)["error"]
    _still_serving(url, expected)


def test_a_client_that_stalls_mid_request_is_cut_off_while_the_others_are_served(server):
    url, expected = server
    body = encode_npz(observation(1))
    outcome = {}

    def stall():
        outcome["stalled"] = _raw(url, _post(body[: len(body) // 2], length=len(body)))

    staller = threading.Thread(target=stall)
    started = time.perf_counter()
    staller.start()
    time.sleep(0.2)
    _still_serving(url, expected)                     # served while the stalled client holds its connection
    staller.join(timeout=30)
    status, reply = outcome["stalled"]
    assert status in (408, None) and time.perf_counter() - started >= TIMEOUT_S * 0.9
    if status:
        assert "stalled after" in json.loads(reply)["error"]


def test_a_client_that_disconnects_before_its_reply_does_not_disturb_the_others(server):
    url, expected = server
    for _ in range(3):
        with socket.create_connection(_address(url), timeout=30) as s:
            s.sendall(_post(encode_npz(dict(observation(2), seed=np.int64(2)))))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")  # RST on close
    _still_serving(url, expected)
    np.testing.assert_allclose(PolicyClient(url).act(observation(2), seed=2), expected[2], rtol=1e-5, atol=1e-5)


def test_connections_beyond_the_limit_get_503_and_the_server_recovers(server):
    url, expected = server
    idle = [socket.create_connection(_address(url), timeout=30) for _ in range(CONNECTIONS)]
    try:
        time.sleep(0.2)
        with pytest.raises(ServerError, match="HTTP 503: server busy"):
            PolicyClient(url).act(observation(3), seed=3)
    finally:
        for s in idle:
            s.close()
    time.sleep(0.2)
    _still_serving(url, expected)


def test_npz_archives_that_unpack_past_the_limit_are_refused():
    from geovla_jax.serving.client import decode_npz
    buf = io.BytesIO()
    np.savez_compressed(buf, big=np.zeros(1 << 20, np.uint8))            # 1 MiB of zeros, ~1 KB compressed
    with pytest.raises(ValueError, match=r"unpack to \d+ bytes, over the limit of 1000"):
        decode_npz(buf.getvalue(), max_bytes=1000)

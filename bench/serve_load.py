"""The policy server under load: N concurrent clients x M requests on loopback; p50/p99 latency, requests/s,
and whether every reply is the one for its own request.

    python bench/serve_load.py                       # 8 clients x 200 requests, tiny random checkpoint
    python bench/serve_load.py --checkpoint=DIR --clients=8 --requests=200
    python bench/serve_load.py --compare_batching    # + the same load, in process, serial vs batched

The server is the real one (`python -m geovla_jax.serve`, a subprocess). Correctness: each client sends
its own observations and seeds; the reply to each is compared with the server's reply to the same
request made alone beforehand, so a reply mixed up between clients would show. --compare_batching runs
both servers in this process with the same load: the serving one (one request per jitted call) and a
prototype that puts the requests waiting together into one call (rows padded to 1, 2, 4 or 8) -- the
measurement behind the choice written in geovla_jax/serving/server.py.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def observation(index: int, size: int = 32) -> dict:
    """A one-row RGB-D observation whose content is seeded by `index`."""
    rng = np.random.default_rng(index)
    k = np.array([[30.0, 0, (size - 1) / 2], [0, 30.0, (size - 1) / 2], [0, 0, 1]], np.float32)
    return {"image": rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8),
            "depth": rng.uniform(0.5, 1.0, (1, size, size)).astype(np.float32),
            "camera_intrinsics": k[None], "camera_extrinsics": np.eye(4, dtype=np.float32)[None],
            "state": rng.uniform(-0.2, 0.2, (1, 8)).astype(np.float32),
            "instruction": [f"pick up object {index}"]}


def write_tiny_checkpoint(workdir: str, config=None, params=None) -> str:
    """A checkpoint of the tiny config (random init unless `params` is given), as train.py writes it."""
    import jax
    import jax.numpy as jnp

    from geovla_jax import checkpoints
    from geovla_jax.configs import libero
    from geovla_jax.data.synthetic import synthetic_batch, synthetic_statistics
    from geovla_jax.models.geovla import GeoVLA, init_params
    from geovla_jax.shared.transforms import model_inputs
    from geovla_jax.training.optimizer import make_optimizer
    from geovla_jax.training.state import TrainState

    config = config or libero.get_config("tiny")
    if params is None:
        batch = {k: jnp.asarray(v) for k, v in model_inputs(synthetic_batch(config, 1), config).items()}
        params = jax.jit(lambda r: init_params(GeoVLA(config.model), config, r, batch))(jax.random.PRNGKey(0))
    zero = jnp.zeros((), jnp.int32)
    state = TrainState(step=zero + 1, params=params, opt_state=make_optimizer(config, params).init(params),
                       rng=jax.random.PRNGKey(0), nonfinite_steps=zero, nonfinite_total=zero)
    ckpt = checkpoints.Checkpointer(workdir, config)
    ckpt.save(1, state, synthetic_statistics(config), force=True)
    ckpt.close()
    return workdir


def start_server(checkpoint: str, *flags: str, timeout: float = 600.0):
    """(process, url) of `python -m geovla_jax.serve` on a free loopback port, once it is listening."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, "-m", "geovla_jax.serve", f"--checkpoint={checkpoint}", "--port=0",
                             *flags], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    deadline, seen = time.time() + timeout, []
    while time.time() < deadline:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        if line.startswith("serving ") and " on http://" in line:
            return proc, line.split(" on ", 1)[1].split()[0]
    proc.kill()
    raise RuntimeError("the server did not start:\n" + "".join(seen[-40:]))


def run_load(url: str, clients: int, requests: int, expected: dict, pool: int) -> dict:
    """`clients` threads, each sending `requests` requests of (observation i, seed i), i cycling over the
    `pool` requests of `expected` ({i: actions}); every reply is compared with expected[i]."""
    from geovla_jax.serving.client import PolicyClient

    latencies, errors, mismatches = [], [], []
    observations = {i: observation(i) for i in range(pool)}

    def client(c):
        remote = PolicyClient(url, timeout=120.0)
        for j in range(requests):
            i = (c * requests + j) % pool
            start = time.perf_counter()
            try:
                actions = remote.act(observations[i], seed=i)
            except Exception as e:  # noqa: BLE001 - counted, reported
                errors.append(f"client {c} request {j}: {type(e).__name__}: {e}")
                continue
            latencies.append(time.perf_counter() - start)
            if not np.allclose(actions, expected[i], rtol=1e-5, atol=1e-5):
                mismatches.append(f"client {c} request {j} (observation {i})")

    threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    ms = np.asarray(latencies) * 1e3
    return {"clients": clients, "requests": clients * requests, "errors": errors, "mismatches": mismatches,
            "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
            "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
            "requests_per_s": len(latencies) / wall, "wall_s": wall}


def answers(url: str, pool: int) -> dict:
    """The server's reply to each pool request made alone (no other request in flight)."""
    from geovla_jax.serving.client import PolicyClient

    remote = PolicyClient(url, timeout=600.0)
    return {i: remote.act(observation(i), seed=i) for i in range(pool)}


class Batcher:
    """Prototype: requests waiting together (up to `max_rows`, `window_s` after the first) share one
    `policy.act` call, rows padded to a power of two; each row keeps its own reply. One noise key per call,
    so a reply depends on its batch-mates: a measurement of speed only."""

    def __init__(self, policy, window_s: float = 0.002, max_rows: int = 8):
        self.policy, self.window_s, self.max_rows = policy, window_s, max_rows
        self._queue = queue.Queue()
        threading.Thread(target=self._serve, daemon=True).start()

    def act(self, obs, seed):
        slot = {"obs": obs, "seed": seed, "done": threading.Event()}
        self._queue.put(slot)
        slot["done"].wait()
        if "error" in slot:
            raise slot["error"]
        return slot["actions"]

    def _serve(self):
        while True:
            batch = [self._queue.get()]
            deadline = time.perf_counter() + self.window_s
            while len(batch) < self.max_rows:
                try:
                    batch.append(self._queue.get(timeout=max(deadline - time.perf_counter(), 0)))
                except queue.Empty:
                    break
            try:
                actions = self._act_rows([s["obs"] for s in batch], batch[0]["seed"])
                for row, slot in enumerate(batch):
                    slot["actions"] = actions[row:row + 1]
            except Exception as e:  # noqa: BLE001 - handed to every waiting request
                for slot in batch:
                    slot["error"] = e
            for slot in batch:
                slot["done"].set()

    def _act_rows(self, observations, seed):
        padded = 1 << (len(observations) - 1).bit_length()
        rows = observations + [observations[-1]] * (padded - len(observations))
        merged = {k: np.concatenate([np.asarray(o[k]) for o in rows]) for k in rows[0] if k != "instruction"}
        merged["instruction"] = [s for o in rows for s in o["instruction"]]
        return self.policy.act(merged, seed=seed)


def compare_batching(checkpoint: str, clients: int, requests: int, pool: int) -> dict:
    """The same load against the serving server and the batching prototype, both in this process."""
    from geovla_jax.serving.policy import GeoVLAPolicy
    from geovla_jax.serving.server import make_server

    policy = GeoVLAPolicy.load(checkpoint)
    out = {}
    for name, act in (("one call per request", None), ("batched (prototype)", Batcher(policy).act)):
        server = make_server(policy, "127.0.0.1", 0, act=act)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        url = "http://%s:%d" % server.server_address[:2]
        if act is not None:        # compile every padded size before measuring
            for rows in (1, 2, 4, 8):
                policy.act({k: (np.concatenate([np.asarray(v)] * rows) if k != "instruction" else v * rows)
                            for k, v in observation(0).items()}, seed=0)
        result = run_load(url, clients, requests, answers(url, pool), pool)
        out[name] = dict(result, errors=len(result["errors"]), mismatches=len(result["mismatches"]))
        server.shutdown()
        server.server_close()
    return out


def main():
    import argparse

    sys.path.insert(0, os.path.join(ROOT, "bench"))
    from common import environment

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="", help="a training work dir (default: a tiny random one)")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=200, help="per client")
    parser.add_argument("--pool", type=int, default=16, help="distinct (observation, seed) requests")
    parser.add_argument("--compare_batching", action="store_true")
    args = parser.parse_args()
    print(environment(), flush=True)
    checkpoint = args.checkpoint or write_tiny_checkpoint(tempfile.mkdtemp(prefix="serve_load_"))
    proc, url = start_server(checkpoint)
    try:
        expected = answers(url, args.pool)
        result = run_load(url, args.clients, args.requests, expected, args.pool)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    print(json.dumps({"server": "python -m geovla_jax.serve", **{k: v for k, v in result.items()
                                                                   if k not in ("errors", "mismatches")},
                      "errors": len(result["errors"]), "mismatches": len(result["mismatches"])}), flush=True)
    if args.compare_batching:
        print(json.dumps(compare_batching(checkpoint, args.clients, args.requests, args.pool)), flush=True)


if __name__ == "__main__":
    main()

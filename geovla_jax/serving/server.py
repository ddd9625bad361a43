"""Serve a trained policy to a real robot over HTTP (stdlib server, `.npz` payloads; see client.py).

    python -m geovla_jax.serving.server --checkpoint=runs/demo [--host=127.0.0.1] [--port=8000]

Binds 127.0.0.1 unless --host says otherwise (the server runs whatever observations it is sent, so
expose it only on a trusted network). Requests are answered one at a time (the policy holds one
compiled function per batch shape); the first request of a new batch size compiles.
"""

from __future__ import annotations

import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
from absl import app, flags

from geovla_jax.serving.client import decode_npz, encode_npz

log = logging.getLogger(__name__)
MAX_BODY = 256 * 2**20          # bytes; a 224 px RGB-D batch of 64 is ~50 MB


def metadata(policy) -> dict:
    m = policy.config.model
    return {"chunk": int(m.chunk), "action_dim": int(m.action_dim), "image_size": int(m.vlm.image_size),
            "point_map_size": int(m.pen.map_size), "variant": str(policy.config.get("variant", "")),
            "num_inference_steps": int(policy.num_steps), "cfg_scale": float(policy.cfg_scale)}


def make_server(policy, host: str = "127.0.0.1", port: int = 8000) -> ThreadingHTTPServer:
    """An HTTP server bound to (host, port) (port 0 = any free port) answering /act and /metadata."""
    from geovla_jax.shared.errors import ObservationError

    lock = threading.Lock()
    info = json.dumps(metadata(policy)).encode()

    class Handler(BaseHTTPRequestHandler):
        def _send(self, code: int, body: bytes, kind: str):
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _error(self, code: int, message: str):
            self._send(code, json.dumps({"error": message}).encode(), "application/json")

        def do_GET(self):
            if self.path == "/metadata":
                return self._send(200, info, "application/json")
            return self._error(404, f"unknown path {self.path!r}; use GET /metadata or POST /act")

        def do_POST(self):
            if self.path != "/act":
                return self._error(404, f"unknown path {self.path!r}; use POST /act")
            size = int(self.headers.get("Content-Length", 0))
            if not 0 < size <= MAX_BODY:
                return self._error(400, f"body of {size} bytes; expected an .npz of 1..{MAX_BODY} bytes")
            try:
                obs = decode_npz(self.rfile.read(size))
            except Exception as e:  # noqa: BLE001 - any unreadable archive is the client's fault
                return self._error(400, f"body is not a readable .npz archive: {e}")
            seed = obs.pop("seed", None)
            try:
                with lock:
                    actions = policy.act(obs, seed=None if seed is None else int(seed))
            except ObservationError as e:
                return self._error(400, str(e))
            except Exception as e:  # noqa: BLE001 - report, keep serving
                log.exception("act failed")
                return self._error(500, f"{type(e).__name__}: {e}")
            self._send(200, encode_npz({"actions": np.asarray(actions, np.float32)}), "application/octet-stream")

        def log_message(self, fmt, *args):
            log.info("%s %s", self.address_string(), fmt % args)

    return ThreadingHTTPServer((host, port), Handler)


_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Training work dir or its checkpoints/ dir.")
_HOST = flags.DEFINE_string("host", "127.0.0.1", "Interface to bind (0.0.0.0 = all: trusted networks only).")
_PORT = flags.DEFINE_integer("port", 8000, "TCP port.")


def main(argv):
    del argv
    if not _CHECKPOINT.value:
        raise app.UsageError("--checkpoint=DIR is required")
    from geovla_jax.serving.policy import GeoVLAPolicy

    policy = GeoVLAPolicy.load(_CHECKPOINT.value)
    server = make_server(policy, _HOST.value, _PORT.value)
    host, port = server.server_address[:2]
    print(f"serving {_CHECKPOINT.value} on http://{host}:{port} (POST /act, GET /metadata)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    app.run(main)

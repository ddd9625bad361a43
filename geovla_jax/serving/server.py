"""Serve a trained policy to a real robot over HTTP (stdlib server, `.npz` payloads; see client.py).

    python -m geovla_jax.serving.server --checkpoint=runs/demo [--host=127.0.0.1] [--port=8000]

Binds 127.0.0.1 unless --host says otherwise (the server runs whatever observations it is sent, so
expose it only on a trusted network). Requests are answered one at a time, in one jitted call each (the
policy holds one compiled function per batch shape; the first request of a new batch size compiles).
Requests that arrive together are not batched into one call: BENCHMARKS.md ("Policy server under
load") has the measurements behind that choice.

What a client can count on, whatever another client does:
  - a body over `max_body` bytes (MAX_BODY) is refused with 413 before it is read, a missing or bad
    Content-Length with 411 / 400, an archive that is not a readable .npz (or unpacks to more than
    MAX_ARRAY_BYTES) with 400, an observation that breaks the contract (serving/observation.py) with 400
    naming the key; the JSON body {"error": message} says which;
  - a client that stalls mid-request is cut off after `timeout_s` (408, or a closed connection), and one
    that disconnects before its reply is dropped quietly; neither holds the policy while it dawdles;
  - at most `max_connections` connections are served at once; more get 503 and a closed connection.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
from absl import app, flags

from geovla_jax.serving.client import decode_npz, encode_npz

log = logging.getLogger(__name__)
MAX_BODY = 256 * 2**20          # bytes of one request body; a 224 px RGB-D batch of 64 is ~50 MB
MAX_ARRAY_BYTES = 2 * MAX_BODY  # bytes its arrays may unpack to (an .npz may be compressed)
REQUEST_TIMEOUT_S = 30.0        # seconds a connection may stall between two reads or writes
MAX_CONNECTIONS = 32            # connections handled at once (each waits its turn for the policy)
_GONE = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError)


def metadata(policy) -> dict:
    m = policy.config.model
    return {"chunk": int(m.chunk), "action_dim": int(m.action_dim), "image_size": int(m.vlm.image_size),
            "point_map_size": int(m.pen.map_size), "variant": str(policy.config.get("variant", "")),
            "num_inference_steps": int(policy.num_steps), "cfg_scale": float(policy.cfg_scale)}


class BadRequest(Exception):
    """A request refused with `code`; the message goes to the client."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def request_seed(obs: dict):
    """The optional `seed` of a request: None or a Python int in the policy's 32-bit range."""
    if "seed" not in obs:
        return None
    seed = np.asarray(obs.pop("seed"))
    if seed.ndim != 0 or seed.dtype.kind not in "iu" or not -2**31 <= int(seed) < 2**31:
        raise BadRequest(400, f"'seed' must be one 32-bit integer, got {seed.dtype} of shape {seed.shape}"
                              + (f" = {seed.item()}" if seed.ndim == 0 else ""))
    return int(seed)


class BoundedServer(ThreadingHTTPServer):
    """A thread per connection, at most `max_connections` at once: beyond that a connection gets 503 and is
    closed at once, so a flood of connections (or of stalled ones) cannot exhaust the process."""

    daemon_threads = True

    def __init__(self, address, handler, max_connections: int):
        super().__init__(address, handler)
        self._slots = threading.BoundedSemaphore(max_connections)
        self._refusals = threading.BoundedSemaphore(max_connections)   # connections being turned away
        self.max_connections = max_connections

    def process_request(self, request, client_address):
        if self._slots.acquire(blocking=False):
            return super().process_request(request, client_address)
        if self._refusals.acquire(blocking=False):
            threading.Thread(target=self._refuse, args=(request,), daemon=True).start()
        else:                  # a flood: no reply at all
            self.shutdown_request(request)

    def _refuse(self, request):
        """503, then what the client still sends is read (for up to a second) before closing: closing on
        unread bytes would reset the connection before the client reads the 503."""
        body = json.dumps({"error": f"server busy: {self.max_connections} connections open; retry"}).encode()
        try:
            request.settimeout(1.0)
            request.sendall(b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                            b"Retry-After: 1\r\nConnection: close\r\nContent-Length: %d\r\n\r\n%s"
                            % (len(body), body))
            request.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline and request.recv(1 << 16):
                pass
        except OSError:
            pass
        finally:
            request.close()
            self._refusals.release()

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request, client_address):
        log.warning("connection from %s:%s ended with an error", *client_address[:2], exc_info=True)


def make_server(policy, host: str = "127.0.0.1", port: int = 8000, *, timeout_s: float = REQUEST_TIMEOUT_S,
                max_body: int = MAX_BODY, max_connections: int = MAX_CONNECTIONS, act=None) -> BoundedServer:
    """An HTTP server bound to (host, port) (port 0 = any free port) answering /act and /metadata.

    act(obs, seed) -> actions answers a request: by default `policy.act`, one request at a time (a lock);
    bench/serve_load.py passes a batching one to measure that alternative.
    """
    from geovla_jax.shared.errors import ObservationError

    if act is None:
        lock = threading.Lock()

        def act(obs, seed):
            with lock:
                return policy.act(obs, seed=seed)

    info = json.dumps(metadata(policy)).encode()

    class Handler(BaseHTTPRequestHandler):
        timeout = timeout_s       # socket timeout of every read and write on the connection

        def _send(self, code: int, body: bytes, kind: str):
            try:
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
            except _GONE as e:    # the client left: nothing to tell it, nothing lost for the others
                log.info("%s went away before its %d reply was sent (%s)", self.address_string(), code,
                         type(e).__name__)
                self.close_connection = True

        def _error(self, code: int, message: str):
            if code >= 400 and code != 404:
                self.close_connection = True
            self._send(code, json.dumps({"error": message}).encode(), "application/json")

        def do_GET(self):
            if self.path == "/metadata":
                return self._send(200, info, "application/json")
            return self._error(404, f"unknown path {self.path!r}; use GET /metadata or POST /act")

        def do_POST(self):
            if self.path != "/act":
                return self._error(404, f"unknown path {self.path!r}; use POST /act")
            try:
                obs = decode_npz(self._body(), max_bytes=MAX_ARRAY_BYTES)
            except BadRequest as e:
                return self._error(e.code, str(e))
            except Exception as e:  # noqa: BLE001 - any unreadable archive is the client's fault
                return self._error(400, f"body is not a readable .npz archive: {type(e).__name__}: {e}")
            try:
                actions = act(obs, request_seed(obs))
            except BadRequest as e:
                return self._error(e.code, str(e))
            except ObservationError as e:
                return self._error(400, str(e))
            except Exception as e:  # noqa: BLE001 - report, keep serving
                log.exception("act failed")
                return self._error(500, f"{type(e).__name__}: {e}")
            self._send(200, encode_npz({"actions": np.asarray(actions, np.float32)}), "application/octet-stream")

        def _body(self) -> bytes:
            """The request body, read only when its declared size is within the limit."""
            if self.headers.get("Transfer-Encoding"):
                raise BadRequest(411, "chunked bodies are not accepted: send a Content-Length")
            length = self.headers.get("Content-Length")
            if length is None:
                raise BadRequest(411, "a Content-Length header is required")
            try:
                size = int(length)
            except ValueError:
                raise BadRequest(400, f"Content-Length {length!r} is not a number") from None
            if size > max_body:
                raise BadRequest(413, f"body of {size} bytes is over the server's limit of {max_body} bytes "
                                      "(geovla_jax.serving.server.MAX_BODY): send fewer or smaller observations")
            if size <= 0:
                raise BadRequest(400, f"body of {size} bytes; expected an .npz archive")
            chunks, got = [], 0
            try:
                while got < size:
                    chunk = self.rfile.read(min(size - got, 1 << 20))
                    if not chunk:
                        break
                    chunks.append(chunk)
                    got += len(chunk)
            except TimeoutError:
                raise BadRequest(408, f"the body stalled after {got} of {size} bytes for {timeout_s:g} s") from None
            if got < size:
                raise BadRequest(400, f"the body ended after {got} of the {size} bytes its Content-Length gave")
            return b"".join(chunks)

        def log_message(self, fmt, *args):
            log.info("%s %s", self.address_string(), fmt % args)

    return BoundedServer((host, port), Handler, max_connections)


_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Training work dir or its checkpoints/ dir.")
_HOST = flags.DEFINE_string("host", "127.0.0.1", "Interface to bind (0.0.0.0 = all: trusted networks only).")
_PORT = flags.DEFINE_integer("port", 8000, "TCP port (0: any free one; the line printed at start says which).")
_TIMEOUT = flags.DEFINE_float("request_timeout_s", REQUEST_TIMEOUT_S,
                              "Seconds a client may stall mid-request before it is cut off.")
_CONNECTIONS = flags.DEFINE_integer("max_connections", MAX_CONNECTIONS,
                                    "Connections handled at once; more are answered 503.")


def main(argv):
    del argv
    if not _CHECKPOINT.value:
        raise app.UsageError("--checkpoint=DIR is required")
    from geovla_jax.serving.policy import GeoVLAPolicy

    policy = GeoVLAPolicy.load(_CHECKPOINT.value)
    server = make_server(policy, _HOST.value, _PORT.value, timeout_s=_TIMEOUT.value,
                         max_connections=_CONNECTIONS.value)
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

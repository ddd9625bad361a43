"""Client of the policy server (`python -m geovla_jax.serving.server`), and the wire format both sides share.

Wire format: HTTP POST `/act` whose body is an `.npz` archive of the observation (the keys of
`GeoVLAPolicy.act`; `instruction` as a numpy unicode array, optional int `seed`); the reply is an `.npz`
with `actions` float32 [B, T, 7]. Archives are read with `allow_pickle=False`: no pickle crosses the
wire. GET `/metadata` returns JSON (chunk, action dim, image size, checkpoint step). Errors come back
with a JSON body {"error": message}: 400 (bad archive or observation), 408 (the body stalled), 411 / 413
(no Content-Length / a body over the server's limit), 503 (too many connections), 500 (the policy failed). Only numpy and the standard
library are needed here, so a robot computer can use this file alone.
"""

from __future__ import annotations

import io
import json
import urllib.error
import urllib.request
import zipfile
from typing import Mapping

import numpy as np


class ServerError(RuntimeError):
    """The server refused or failed a request; the message is the server's."""


def encode_npz(arrays: Mapping) -> bytes:
    """dict of arrays / lists of str / scalars -> .npz bytes (strings become unicode arrays)."""
    buf = io.BytesIO()
    out = {}
    for key, value in arrays.items():
        if isinstance(value, str):
            value = np.asarray(value)
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], (str, bytes)):
            value = np.asarray([v.decode() if isinstance(v, bytes) else v for v in value])
        value = np.asarray(value)
        if value.dtype == object:
            raise TypeError(f"encode_npz: {key!r} has dtype object; send numbers or strings")
        out[key] = value
    np.savez(buf, **out)
    return buf.getvalue()


def decode_npz(data: bytes, max_bytes: int | None = None) -> dict:
    """.npz bytes -> dict of numpy arrays (no pickle); unicode arrays of rank 1 become lists of str.
    max_bytes: refuse (ValueError) an archive whose arrays would unpack to more (a compressed bomb)."""
    if max_bytes is not None:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
        if unpacked > max_bytes:
            raise ValueError(f"its arrays unpack to {unpacked} bytes, over the limit of {max_bytes}")
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        out = {k: archive[k] for k in archive.files}
    for k, v in out.items():
        if v.dtype.kind == "U":
            out[k] = str(v) if v.ndim == 0 else [str(s) for s in v.reshape(-1)]
    return out


class PolicyClient:
    """`PolicyClient("http://127.0.0.1:8000").act(obs)` -> actions [B, T, 7], like GeoVLAPolicy.act."""

    def __init__(self, url: str = "http://127.0.0.1:8000", timeout: float = 60.0):
        self.url = url.rstrip("/")
        self.timeout = timeout

    def _request(self, path: str, body: bytes | None = None) -> bytes:
        req = urllib.request.Request(self.url + path, data=body, method="POST" if body is not None else "GET",
                                     headers={"Content-Type": "application/octet-stream"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return resp.read()
        except urllib.error.HTTPError as e:
            detail = e.read().decode(errors="replace")
            try:
                detail = json.loads(detail)["error"]
            except (ValueError, KeyError):
                pass
            raise ServerError(f"{self.url}{path}: HTTP {e.code}: {detail}") from None

    def metadata(self) -> dict:
        return json.loads(self._request("/metadata"))

    def act(self, obs: Mapping, seed: int | None = None) -> np.ndarray:
        payload = dict(obs)
        if seed is not None:
            payload["seed"] = np.int64(seed)
        return decode_npz(self._request("/act", encode_npz(payload)))["actions"]

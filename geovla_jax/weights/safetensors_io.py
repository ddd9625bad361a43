"""Read safetensors files without torch: header parsing and zero-copy memory-mapped tensor views.

`safetensors.numpy` cannot return bfloat16 (numpy has no such dtype) and OpenVLA ships bf16, so this
reads the format directly (8-byte little-endian header length, JSON header, raw row-major data) and
views bf16 through `ml_dtypes`. Views are backed by the page cache, not by process memory, which is
what lets the loader stream a 15 GB checkpoint.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
from contextlib import contextmanager
from typing import Iterator, NamedTuple

import ml_dtypes
import numpy as np

DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_,
}


class TensorInfo(NamedTuple):
    dtype: np.dtype
    shape: tuple
    start: int   # byte offset from the start of the data section
    end: int


def read_header(path: str) -> dict[str, TensorInfo]:
    """Name -> TensorInfo for every tensor in the file (metadata entry dropped)."""
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise ValueError(f"{path}: not a safetensors file (shorter than 8 bytes)")
        (n,) = struct.unpack("<Q", raw)
        if n > os.path.getsize(path) - 8:
            raise ValueError(f"{path}: not a safetensors file (header length {n} exceeds the file)")
        header = json.loads(f.read(n))
    out = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        if entry["dtype"] not in DTYPES:
            raise ValueError(f"{path}: tensor {name!r} has unsupported dtype {entry['dtype']}")
        start, end = entry["data_offsets"]
        out[name] = TensorInfo(np.dtype(DTYPES[entry["dtype"]]), tuple(entry["shape"]), start, end)
    return out


@contextmanager
def open_tensors(path: str) -> Iterator["callable"]:
    """Context yielding `get(name) -> read-only np.ndarray view` into the memory-mapped file.

    Views must not outlive the context (copy what you keep)."""
    infos = read_header(path)
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        def get(name):
            info = infos[name]
            count = int(np.prod(info.shape, dtype=np.int64))
            if info.end - info.start != count * info.dtype.itemsize:
                raise ValueError(f"{path}: tensor {name!r} byte range does not match shape {info.shape}")
            return np.frombuffer(mm, info.dtype, count, 8 + n + info.start).reshape(info.shape)
        yield get
    finally:
        try:
            mm.close()
        except BufferError:   # a caller still holds a view; the map is freed with it
            pass

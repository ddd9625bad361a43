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


class TensorFile:
    """Read-only views into one memory-mapped safetensors file: `tensors(name)` -> np.ndarray.

    `release(name)` drops the file pages of a tensor from this process (madvise DONTNEED): the page
    cache keeps them, but they stop counting as the process's memory, so a loader that releases each
    tensor after copying what it needs never holds more than one tensor's pages at a time.
    """

    def __init__(self, path: str):
        self.path = path
        self.infos = read_header(path)
        with open(path, "rb") as f:
            (self._header_len,) = struct.unpack("<Q", f.read(8))
            self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)

    def _range(self, name):
        info = self.infos[name]
        return 8 + self._header_len + info.start, 8 + self._header_len + info.end

    def __call__(self, name: str) -> np.ndarray:
        info = self.infos[name]
        count = int(np.prod(info.shape, dtype=np.int64))
        if info.end - info.start != count * info.dtype.itemsize:
            raise ValueError(f"{self.path}: tensor {name!r} byte range does not match shape {info.shape}")
        return np.frombuffer(self._mm, info.dtype, count, self._range(name)[0]).reshape(info.shape)

    def release(self, name: str) -> None:
        start, end = self._range(name)
        page = mmap.PAGESIZE
        lo, hi = (start // page) * page, -(-end // page) * page
        if hasattr(self._mm, "madvise") and hi > lo:
            self._mm.madvise(mmap.MADV_DONTNEED, lo, min(hi, len(self._mm)) - lo)

    def close(self) -> None:
        try:
            self._mm.close()
        except BufferError:   # a caller still holds a view; the map is freed with it
            pass


@contextmanager
def open_tensors(path: str) -> Iterator[TensorFile]:
    """Context yielding a `TensorFile` (callable: name -> read-only view). Views must not outlive it."""
    file = TensorFile(path)
    try:
        yield file
    finally:
        file.close()

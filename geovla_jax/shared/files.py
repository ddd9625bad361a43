"""Atomic file writes: a reader (a resuming sweep, a second process, a crashed run's successor) sees the
old file or the new one, never a torn one.

The file is written under a temporary sibling name and renamed over the target (rename is atomic on
POSIX file systems and object stores that tf.io.gfile supports). `fs` lets the same logic run through
tf.io.gfile for gs:// and other remote paths (data/tfds_dir.py passes it); the default is the local OS.
"""

from __future__ import annotations

import json
import os
from typing import Callable


class LocalFs:
    """The four file-system calls atomic_write needs, on the local OS."""

    makedirs = staticmethod(lambda d: os.makedirs(d, exist_ok=True))
    exists = staticmethod(os.path.exists)
    remove = staticmethod(os.remove)
    rename = staticmethod(os.replace)


def atomic_write(path: str, write: Callable[[str], None], *, fs=LocalFs, suffix: str = "") -> str:
    """`write(tmp)` fills a temporary sibling of `path` (ending in `suffix`, for writers such as np.savez
    that append their own extension), which is then renamed onto `path`. On error the temporary file is
    removed and `path` is untouched."""
    parent = os.path.dirname(path)
    if parent:
        fs.makedirs(parent)
    tmp = f"{path}.tmp{os.getpid()}{suffix}"
    try:
        write(tmp)
        fs.rename(tmp, path)
    except BaseException:
        if fs.exists(tmp):
            fs.remove(tmp)
        raise
    return path


def write_text(path: str, text: str, *, fs=LocalFs, open_fn=open) -> str:
    """`text` into `path` atomically (open_fn: how `fs` opens a file for writing, e.g. tf.io.gfile.GFile)."""

    def write(tmp):
        with open_fn(tmp, "w") as f:
            f.write(text)

    return atomic_write(path, write, fs=fs)


def write_json(path: str, value, **kwargs) -> str:
    """`value` as indented JSON into `path` atomically."""
    return write_text(path, json.dumps(value, indent=1), **kwargs)

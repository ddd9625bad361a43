"""A small tmpfs that a test can fill, make read-only and give back: a real full or read-only disk under
orbax and the metrics writer, not an injected error.

Mounting needs the right to (root, as on the CI machines); where it is missing, `SmallDisk.mount` says
why and the tests that need it skip.
"""

from __future__ import annotations

import os
import subprocess


class SmallDisk:
    """A tmpfs of `size_mb` MiB mounted at `path` (created); `close()` unmounts it."""

    def __init__(self, path, size_mb: int = 64):
        self.path = str(path)
        os.makedirs(self.path, exist_ok=True)
        self._run("mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", self.path)
        self._filler = os.path.join(self.path, "filler")
        self._read_only = False

    @staticmethod
    def _run(*cmd):
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise OSError(f"{' '.join(cmd)}: {done.stderr.strip() or done.returncode}")

    @classmethod
    def mount(cls, path, size_mb: int = 64) -> "SmallDisk | str":
        """A SmallDisk, or the reason none can be mounted here."""
        try:
            return cls(path, size_mb)
        except OSError as err:
            return f"cannot mount a tmpfs ({err})"

    def fill(self, leave_bytes: int = 64 << 10) -> None:
        """Take all the free space but `leave_bytes` (room for a few metrics lines, not a checkpoint)."""
        st = os.statvfs(self.path)
        with open(self._filler, "ab") as f:
            f.write(b"\0" * max(st.f_bavail * st.f_frsize - leave_bytes, 0))

    def free(self) -> None:
        if os.path.exists(self._filler):
            os.remove(self._filler)

    def read_only(self, on: bool = True) -> None:
        """New opens for writing fail with EROFS (a read-only bind mount over the disk: a remount of the
        tmpfs itself is refused while a writer, e.g. TensorBoard's event file, is open)."""
        if on and not self._read_only:
            self._run("mount", "--bind", self.path, self.path)
            self._run("mount", "-o", "remount,bind,ro", self.path)
        elif not on and self._read_only:
            self._run("umount", self.path)
        self._read_only = on

    def close(self) -> None:
        self.read_only(False)
        self._run("umount", "-l", self.path)

"""A progress bar on the standard library, for what runs in LIBERO's venv (which has no tqdm)."""

from __future__ import annotations

import sys
import time


class Progress:
    """`label  12/50 ep [####......] 24% | success 0.25 | 3.1 steps/s | eta 4:10` on one stderr line,
    redrawn at most twice a second (a line per update when stderr is not a terminal, at most every 10 s)."""

    def __init__(self, total: int, label: str, done: int = 0, stream=None):
        self.total, self.label, self.done = total, label, done
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.start, self.start_done, self.last = time.time(), done, 0.0
        self.fields: dict = {}

    def update(self, n: int = 0, **fields):
        self.done += n
        self.fields.update(fields)
        now = time.time()
        if now - self.last >= (0.5 if self.tty else 10.0) or self.done >= self.total:
            self.last = now
            self._draw(now)

    def _draw(self, now):
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        rate = (self.done - self.start_done) / max(now - self.start, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        extra = "".join(f" | {k} {v}" for k, v in self.fields.items())
        eta_text = f"{int(eta // 60)}:{int(eta % 60):02d}" if eta == eta else "?"
        line = f"{self.label} {self.done}/{self.total} [{bar}] {100 * frac:.0f}%{extra} | eta {eta_text}"
        self.stream.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        self.stream.flush()

    def close(self):
        self._draw(time.time())
        if self.tty:
            self.stream.write("\n")
        self.stream.flush()

"""A dependency-free progress bar for long jobs (extraction, training) with rate and time left."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "extract", unit="frames") as bar: bar.update(n)``.

    Redraws at most a few times a second on a terminal; off a terminal (CI, logs) it prints a line
    every ``log_every`` seconds instead, so logs stay short.
    """

    def __init__(self, total: int | None, desc: str, unit: str = "it", stream=None, log_every: float = 10.0):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.log_every = log_every
        self.n = 0
        self.postfix = ""
        self.start = self._last = time.perf_counter()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        now = time.perf_counter()
        if now - self._last >= (0.2 if self.tty else self.log_every):
            self._last = now
            self._draw(end="\r" if self.tty else "\n")

    def _draw(self, end: str) -> None:
        elapsed = time.perf_counter() - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        if self.total:
            frac = min(self.n / self.total, 1.0)
            bar = "#" * int(frac * 24)
            left = (self.total - self.n) / rate if rate > 0 else float("inf")
            eta = f"{left:5.0f}s left" if left != float("inf") else "  ?s left"
            line = f"{self.desc}: [{bar:<24}] {self.n}/{self.total} {self.unit} {rate:7.1f} {self.unit}/s {eta}"
        else:
            line = f"{self.desc}: {self.n} {self.unit} {rate:7.1f} {self.unit}/s"
        if self.postfix:
            line += f" {self.postfix}"
        self.stream.write(line + end)
        self.stream.flush()

    def close(self) -> None:
        self._draw(end="\n")

"""A minimal progress bar for long work: drawn on stderr only when it is a terminal."""

from __future__ import annotations

import sys
import time


class Progress:
    """``with Progress(total, "label") as p: p.advance(k)``; silent without a TTY or if disabled."""

    def __init__(self, total: float, label: str = "", *, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.total, self.label, self.done = float(total), label, 0.0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def __enter__(self):
        self._draw(force=True)
        return self

    def __exit__(self, *exc):
        if self.enabled:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()

    def advance(self, amount: float = 1.0, label: str | None = None) -> None:
        self.done = min(self.total, self.done + amount)
        if label is not None:
            self.label = label
        self._draw()

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        self.stream.write(f"\r{self.label:<28.28} [{bar}] {100 * frac:5.1f}% {now - self.t0:6.1f} s")
        self.stream.flush()

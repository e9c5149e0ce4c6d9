"""A terminal progress bar for long work; silent when not on a terminal or when asked."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`with Progress("processing", total=17) as p: p.update(done)`; draws on stderr.

    Draws only when `enabled` and the stream is a terminal, so `--json` output and logs
    stay clean. Redraws at most every 0.1 s.
    """

    def __init__(
        self, label: str, total: float, *, enabled: bool = True, stream: TextIO | None = None
    ) -> None:
        self.label = label
        self.total = max(float(total), 1e-12)
        self.done = 0.0
        self.stream = stream or sys.stderr
        self.enabled = enabled and self.stream.isatty()
        self._last = 0.0
        self._note = ""

    def __enter__(self) -> Progress:
        self._draw(force=True)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()

    def advance(self, amount: float = 1.0, note: str = "") -> None:
        self.update(self.done + amount, note)

    def update(self, done: float, note: str = "") -> None:
        self.done = min(float(done), self.total)
        if note:
            self._note = note
        self._draw()

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        frac = self.done / self.total
        width = 30
        filled = round(frac * width)
        bar = "#" * filled + "-" * (width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {frac * 100:5.1f}% {self._note[:40]:<40}")
        self.stream.flush()

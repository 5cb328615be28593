"""A plain-text progress bar for the command line (stderr, so stdout stays machine-readable)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 30


class ProgressBar:
    """Draws ``label [#####     ] done/total elapsed`` in place on a terminal, one line per update elsewhere."""

    def __init__(self, label: str, stream: TextIO | None = None) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.started = time.monotonic()
        self.interactive = self.stream.isatty()
        self._last_percent = -1

    def __call__(self, done: int, total: int) -> None:
        fraction = done / total if total else 1.0
        percent = int(fraction * 100)
        if not self.interactive and percent // 10 == self._last_percent // 10 and done != total:
            return  # in logs, one line per 10 % is enough
        self._last_percent = percent
        filled = int(fraction * BAR_WIDTH)
        bar = "#" * filled + " " * (BAR_WIDTH - filled)
        line = f"{self.label} [{bar}] {done}/{total} {time.monotonic() - self.started:5.1f} s"
        end = "\n" if done == total or not self.interactive else ""
        self.stream.write(("\r" if self.interactive else "") + line + end)
        self.stream.flush()

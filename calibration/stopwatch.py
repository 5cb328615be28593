"""Stage timings from an injected clock: the calibration core reads no clocks of its own."""

from __future__ import annotations

from collections.abc import Callable


class Stopwatch:
    """Seconds spent per stage, summed over laps; without a clock it records nothing."""

    def __init__(self, clock: Callable[[], float] | None) -> None:
        self._clock = clock
        self._last = clock() if clock else 0.0
        self.timings_s: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        """Charge the time since the previous lap to ``stage``."""
        if self._clock is not None:
            now = self._clock()
            self.timings_s[stage] = self.timings_s.get(stage, 0.0) + now - self._last
            self._last = now

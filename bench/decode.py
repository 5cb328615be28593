"""Decoding alone, in worker processes: the floor under a calibration's time (robustness bench).

A module of its own so its worker processes import only the playback reader, as the
calibration's own workers import only what they run.
"""

from __future__ import annotations

from pathlib import Path

from cameras.playback import read_recording


def decode_only(path: Path) -> int:
    """Read one recording completely and drop it; the number of depth frames it held."""
    return len(read_recording(path).depth.images)

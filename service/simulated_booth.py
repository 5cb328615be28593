"""What a simulated booth (the virtual booth, or a recording set played back) knows beyond its
cameras: the cube heights it can serve and the exact camera poses."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cameras.interface import CameraBackend
from cameras.playback_backend import captures_by_height
from cameras.recording_set import GROUND_TRUTH_FILE, open_recording_set


def simulated_ground_truth(backend: CameraBackend) -> dict[str, Any] | None:
    """The exact camera poses a simulated booth knows (virtual booth, or a virtual-booth recording set)."""
    truth = getattr(backend, "ground_truth", None)
    if callable(truth):
        return truth()
    root = getattr(backend, "root", None)
    if isinstance(root, Path) and (root / GROUND_TRUTH_FILE).is_file():
        return json.loads((root / GROUND_TRUTH_FILE).read_text(encoding="utf-8"))
    return None


def booth_heights(backend: CameraBackend) -> list[int]:
    """The cube heights a simulated booth can serve (1 = h01); empty for the live booth (any height)."""
    virtual = getattr(backend, "virtual_booth", None)
    if virtual is not None:
        return sorted({position.height_index for position in virtual.positions})
    root = getattr(backend, "root", None)
    if isinstance(root, Path):
        return sorted(captures_by_height(list(open_recording_set(root).positions)))
    return []

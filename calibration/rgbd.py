"""One camera's depth and colour at one instant: the input of the calibration pipeline."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera_model import Intrinsics

# D4xx firmware writes 65535 for saturated or otherwise unusable pixels; like 0, it is no data
INVALID_DEPTH_RAW = np.iinfo(np.uint16).max


@dataclass(frozen=True, slots=True, eq=False)
class RGBDFrame:
    """Depth and colour from one camera, with everything needed to relate their pixels.

    ``depth_raw`` is (H, W) uint16 in units of ``depth_scale`` metres (0 = no data);
    ``color_rgb`` is (h, w, 3) uint8 RGB, or None when the recording has no colour stream;
    ``color_from_depth`` (4, 4) maps depth-sensor points to colour-sensor points (metres).
    """

    serial: str
    depth_raw: np.ndarray
    depth_scale: float
    depth_intrinsics: Intrinsics
    color_rgb: np.ndarray | None
    color_intrinsics: Intrinsics | None
    color_from_depth: np.ndarray
    depth_timestamp_ms: float = 0.0
    color_timestamp_ms: float = 0.0
    depth_frame_number: int = 0
    color_frame_number: int = 0

    @property
    def depth_m(self) -> np.ndarray:
        """Depth image (H, W) in metres, 0 where there is no data (raw 0 or saturated 65535)."""
        depth = self.depth_raw.astype(np.float64) * self.depth_scale
        depth[self.depth_raw == INVALID_DEPTH_RAW] = 0.0
        return depth

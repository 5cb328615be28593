"""Camera previews: a camera's latest frame (the backend keeps it in memory, never on disk) as a
JPEG with the cube mask drawn, and what the cube check found."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera_model import deproject, project
from calibration.errors import CalibrationError
from calibration.features import FeatureParams, observe_cube_with_diagnostics
from calibration.observation import CubeObservation
from calibration.rgbd import RGBDFrame
from calibration.transforms import apply_transform
from cameras.capture import partial_view_note
from service.errors import CaptureFailedError

JPEG_QUALITY = 85
MASK_COLOUR_RGB = (255, 0, 255)  # magenta: never the cube's green
MASK_ALPHA = 0.45  # how strongly the mask tints the colour image
MASK_SPLAT_PX = 5  # depth-pixel mask points are dilated this much in the colour image


@dataclass(frozen=True, slots=True)
class Preview:
    """A camera's colour image with the cube mask drawn (JPEG bytes) and what the check found."""

    jpeg: bytes
    cube_seen: bool
    three_faces: bool
    note: str


def _mask_in_colour(frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
    """The depth-image cube mask mapped into the colour image (uint8, 0/255)."""
    assert frame.color_rgb is not None and frame.color_intrinsics is not None
    height, width = frame.color_rgb.shape[:2]
    out = np.zeros((height, width), dtype=np.uint8)
    rows, cols = np.nonzero(mask)
    depth = frame.depth_m[rows, cols]
    keep = depth > 0
    if not np.any(keep):
        return out
    points = deproject(frame.depth_intrinsics, np.column_stack([cols, rows])[keep], depth[keep])
    pixels = project(frame.color_intrinsics, apply_transform(frame.color_from_depth, points))
    pixels = pixels[np.all(np.isfinite(pixels), axis=1)].round().astype(int)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    out[pixels[inside, 1], pixels[inside, 0]] = 255
    return cv2.dilate(out, np.ones((MASK_SPLAT_PX, MASK_SPLAT_PX), np.uint8))


def render_preview(frame: RGBDFrame, params: FeatureParams, edge_m: float) -> Preview:
    """Segment and fit the cube on one frame; draw the mask over the colour image as JPEG."""
    if frame.color_rgb is None or frame.color_intrinsics is None:
        raise CaptureFailedError(f"camera {frame.serial}: the recording has no colour stream")
    try:
        diagnostics = observe_cube_with_diagnostics([frame], "preview", edge_m=edge_m, params=params)
    except CalibrationError as error:
        diagnostics, note = None, str(error)
    image = frame.color_rgb.copy()
    mask = diagnostics.mask if diagnostics is not None else None
    seen = mask is not None and mask.found
    if seen and mask is not None:
        region = _mask_in_colour(frame, mask.mask) > 0
        tint = np.array(MASK_COLOUR_RGB, dtype=np.float64)
        image[region] = (image[region] * (1 - MASK_ALPHA) + tint * MASK_ALPHA).astype(np.uint8)
        contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, MASK_COLOUR_RGB, 2)
    result = diagnostics.result if diagnostics is not None else None
    three = isinstance(result, CubeObservation) and result.complete
    if isinstance(result, CubeObservation):
        note = "" if three else partial_view_note(result)
    elif result is not None:
        note = result.reason
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise CaptureFailedError(f"camera {frame.serial}: the preview could not be encoded")
    return Preview(encoded.tobytes(), seen, three, note)

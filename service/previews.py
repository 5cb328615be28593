"""Camera previews: a camera's latest frame (the backend keeps it in memory, never on disk) as a
JPEG with the cube region drawn, and what the cube check found (:class:`PreviewChecks`)."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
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


FrameKey = tuple[int, float]  # a frame's depth frame number and device timestamp (ms)
FIRST_CHECK_WAIT_S = 10.0  # a camera's first preview waits this long for its first cube check
CHECK_WORKERS = 1  # cube checks at a time: at most one core, whatever the page asks for
CHECK_INTERVAL_S = 1.0  # a camera's cube is checked again at most this often (the page asks every 0.9 s)


def frame_key(frame: RGBDFrame) -> FrameKey:
    return (frame.depth_frame_number, frame.depth_timestamp_ms)


@dataclass(frozen=True, slots=True, eq=False)
class CubeCheck:
    """What the cube check found on one frame (``key``): the cube's pixels in the colour image
    ((h, w) bool, None when no cube was seen), whether its three faces were found, and why not."""

    key: FrameKey
    region: np.ndarray | None
    three_faces: bool
    note: str


def check_cube(frame: RGBDFrame, params: FeatureParams, edge_m: float) -> CubeCheck:
    """Segment and fit the cube on one frame (the costly part of a preview: 0.1-0.3 s at 848x480)."""
    if frame.color_rgb is None or frame.color_intrinsics is None:
        raise CaptureFailedError(f"camera {frame.serial}: the recording has no colour stream")
    try:
        diagnostics = observe_cube_with_diagnostics([frame], "preview", edge_m=edge_m, params=params)
    except CalibrationError as error:
        return CubeCheck(frame_key(frame), None, False, str(error))
    mask = diagnostics.mask
    region = _mask_in_colour(frame, mask.mask) > 0 if mask is not None and mask.found else None
    result = diagnostics.result
    if isinstance(result, CubeObservation):
        three = result.complete
        note = "" if three else partial_view_note(result)
    else:
        three, note = False, getattr(result, "reason", "")
    return CubeCheck(frame_key(frame), region, three, note)


def draw_preview(frame: RGBDFrame, check: CubeCheck | None) -> Preview:
    """The frame's colour image with the check's cube region drawn, as JPEG (a few milliseconds)."""
    if frame.color_rgb is None:
        raise CaptureFailedError(f"camera {frame.serial}: the recording has no colour stream")
    image = frame.color_rgb.copy()
    region = check.region if check is not None else None
    if region is not None and region.shape == image.shape[:2]:
        tint = np.array(MASK_COLOUR_RGB, dtype=np.float64)
        image[region] = (image[region] * (1 - MASK_ALPHA) + tint * MASK_ALPHA).astype(np.uint8)
        contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, MASK_COLOUR_RGB, 2)
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise CaptureFailedError(f"camera {frame.serial}: the preview could not be encoded")
    if check is None:
        return Preview(encoded.tobytes(), False, False, "checking for the cube")
    return Preview(encoded.tobytes(), region is not None, check.three_faces, check.note)


class PreviewChecks:
    """Each camera's newest cube check, made in the background on at most CHECK_WORKERS frames at a
    time. A live preview shows its camera's newest frame at once, with the region and verdict of
    that camera's newest finished check (checking every frame of twelve cameras at 1 Hz would take
    more than the booth PC's two cores); a frame that must be judged itself (``wait``: a simulated
    booth's capture) waits for its own check. A camera's first preview waits for its first check.
    While :meth:`held` (a capture runs) no new check starts: the capture has the CPU."""

    def __init__(self, params: FeatureParams, edge_m: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._params, self._edge_m = params, edge_m
        self._clock = clock
        self._pool = ThreadPoolExecutor(CHECK_WORKERS, thread_name_prefix="preview-check")
        self._lock = threading.Lock()
        self._checks: dict[str, CubeCheck] = {}
        self._checked_at: dict[str, float] = {}
        self._running: dict[str, Future[CubeCheck]] = {}
        self._holds = 0
        self._drawn: dict[str, tuple[FrameKey, FrameKey | None, Preview]] = {}  # an unchanged frame is drawn once

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """No new cube check starts inside this block (previews still draw the newest frame)."""
        with self._lock:
            self._holds += 1
        try:
            yield
        finally:
            with self._lock:
                self._holds -= 1

    def preview(self, frame: RGBDFrame, wait: bool) -> Preview:
        serial, key = frame.serial, frame_key(frame)
        with self._lock:
            check = self._checks.get(serial)
            running = self._running.get(serial)
            due = check is None or wait or self._clock() - self._checked_at.get(serial, -CHECK_INTERVAL_S) >= \
                CHECK_INTERVAL_S
            free = check is None or wait or not self._holds
            if (check is None or check.key != key) and running is None and due and free:
                self._checked_at[serial] = self._clock()
                running = self._running[serial] = self._pool.submit(self._check, frame)
        if running is not None and (check is None or (wait and check.key != key)):
            with contextlib.suppress(TimeoutError):  # drawn without a region; the check lands for a later preview
                check = running.result(timeout=FIRST_CHECK_WAIT_S)
        return self._draw(frame, key, check)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _check(self, frame: RGBDFrame) -> CubeCheck:
        try:
            check = check_cube(frame, self._params, self._edge_m)
            with self._lock:
                self._checks[frame.serial] = check
            return check
        finally:
            with self._lock:
                self._running.pop(frame.serial, None)

    def _draw(self, frame: RGBDFrame, key: FrameKey, check: CubeCheck | None) -> Preview:
        drawn_for = check.key if check is not None else None
        with self._lock:
            cached = self._drawn.get(frame.serial)
        if cached is not None and cached[:2] == (key, drawn_for):
            return cached[2]
        preview = draw_preview(frame, check)
        with self._lock:
            self._drawn[frame.serial] = (key, drawn_for, preview)
        return preview

"""Did the cube stay still during a capture? Its depth in the first and the last frameset must agree.

A stereo camera measures disparity, so its depth noise grows with the square of the distance:
``sigma_z = z^2 * sigma_d / (f * B)`` (``f`` the depth focal length in pixels, ``B`` the stereo
baseline, ``sigma_d`` the subpixel disparity noise). A fixed millimetre threshold would call a
still cube at 2 m moving (about 16 mm of noise per pixel for a D435) or miss a moving one at
0.6 m. So the check compares the cube's pixels (found in the first frame) between the first and
the last frame against the noise at each pixel's own depth:

- a pixel *changed* when its depth moved by more than :data:`CHANGED_SIGMAS` times the noise of a
  difference of two frames (``sqrt(2) sigma_z``); the cube moved when more than
  :data:`MOVED_FRACTION` of its pixels changed (a sideways move or a swing turns its outline
  into background: large jumps; a real D435's consecutive frames of a still scene change
  0.3-0.7 % of their pixels by this test);
- or when the median depth change exceeds the noise of one pixel at the median depth (a move
  along the camera's axis; the median of thousands of pixels is far steadier than one pixel).

Segmentation runs on every second pixel (a quarter of the work; the outline is still found to
two pixels), which keeps a 12-camera capture's checks well under its time budget.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.rgbd import RGBDFrame
from calibration.segmentation import SegmentationParams, segment_cube
from cameras.errors import CameraDeviceError
from cameras.recording import Recording

DISPARITY_NOISE_PX = 0.1  # RMS subpixel disparity noise of a D4xx on a textured surface (Intel quotes 0.08 typical)
STEREO_BASELINE_M = 0.050  # D435/D455 are 50/95 mm, D415 55 mm: the shortest common one is the noisiest
CHANGED_SIGMAS = 5.0  # a still pixel's depth difference stays within 5 sigma but for outliers (flying pixels)
MOVED_FRACTION = 0.05  # share of the cube's pixels that changed above which the cube moved
MEDIAN_SIGMAS = 1.0  # median depth change, in one pixel's noise at the median depth, above which it moved
MIN_PIXELS = 50  # fewer cube pixels valid in both frames (at the check's resolution): nothing to judge
DECIMATION = 2  # the check segments and compares every second pixel of frames at least this wide x 320
MIN_WIDTH_TO_DECIMATE_PX = 640
WORKERS = 2  # segmentation (OpenCV) releases the GIL: two checks at a time on a 2-core booth PC


def depth_noise_m(depth_m: np.ndarray | float, focal_px: float, baseline_m: float = STEREO_BASELINE_M,
                  disparity_noise_px: float = DISPARITY_NOISE_PX) -> np.ndarray | float:
    """Per-pixel RMS depth noise (m) of a stereo camera at ``depth_m`` (m): ``z^2 sigma_d / (f B)``."""
    return np.square(depth_m) * disparity_noise_px / (focal_px * baseline_m)


@dataclass(frozen=True, slots=True)
class Stillness:
    """What the check saw: ``pixels`` of the cube compared, the median depth change (m, last minus
    first), the share of pixels that changed beyond noise, the per-pixel noise at the cube's median
    depth (m) and that depth (m). ``checked`` is False when there was nothing to compare (one
    frame, or no cube found in the first frame); ``reason`` then says why."""

    checked: bool
    moved: bool = False
    pixels: int = 0
    median_shift_m: float = 0.0
    changed_fraction: float = 0.0
    noise_m: float = 0.0
    depth_m: float = 0.0
    reason: str = ""

    def describe(self) -> str:
        if not self.checked:
            return f"stillness not checked: {self.reason}"
        return (f"the cube's depth at {self.depth_m:.2f} m changed by {self.median_shift_m * 1000:+.1f} mm "
                f"(noise {self.noise_m * 1000:.1f} mm) and {self.changed_fraction:.0%} of its {self.pixels} "
                f"pixels changed beyond noise between the first and the last frame")


def compare_depths(first: RGBDFrame, last: RGBDFrame, region: np.ndarray, baseline_m: float = STEREO_BASELINE_M,
                   focal_px: float | None = None) -> Stillness:
    """Compare the depth of ``region`` ((H, W) bool, depth pixels) in two frames of one camera;
    ``focal_px`` is the depth sensor's focal length at its native resolution (default: the frames')."""
    z_first, z_last = first.depth_m, last.depth_m
    valid = region & (z_first > 0) & (z_last > 0)
    count = int(np.count_nonzero(valid))
    if count < MIN_PIXELS:
        return Stillness(False, pixels=count, reason=f"only {count} cube pixels have depth in both frames")
    depth = z_first[valid]
    change = z_last[valid] - depth
    focal_px = focal_px or min(first.depth_intrinsics.fx, first.depth_intrinsics.fy)
    noise = depth_noise_m(depth, focal_px, baseline_m)
    changed = float(np.mean(np.abs(change) > CHANGED_SIGMAS * math.sqrt(2.0) * noise))
    median_depth = float(np.median(depth))
    median_noise = float(depth_noise_m(median_depth, focal_px, baseline_m))
    shift = float(np.median(change))
    moved = changed > MOVED_FRACTION or abs(shift) > MEDIAN_SIGMAS * median_noise
    return Stillness(True, moved, count, shift, changed, median_noise, median_depth)


def check_stillness(first: RGBDFrame, last: RGBDFrame, params: SegmentationParams | None = None,
                    baseline_m: float = STEREO_BASELINE_M) -> Stillness:
    """Whether the cube (segmented in ``first``) kept its depth until ``last`` (same camera)."""
    params = params or SegmentationParams()
    focal_px = min(first.depth_intrinsics.fx, first.depth_intrinsics.fy)  # the noise is the sensor's, not the check's
    step = DECIMATION if first.depth_intrinsics.width >= MIN_WIDTH_TO_DECIMATE_PX else 1
    if step > 1:
        first, last, params = _decimated(first, step), _decimated(last, step), _decimated_params(params, step)
    cube = segment_cube(first, params)
    if not cube.found:
        return Stillness(False, reason=f"no cube in the first frame ({cube.reason})")
    return compare_depths(first, last, cube.mask, baseline_m, focal_px)


def _decimated_intrinsics(intrinsics: Intrinsics, step: int) -> Intrinsics:
    return dataclasses.replace(
        intrinsics, width=-(-intrinsics.width // step), height=-(-intrinsics.height // step),
        fx=intrinsics.fx / step, fy=intrinsics.fy / step, ppx=intrinsics.ppx / step, ppy=intrinsics.ppy / step,
    )


def _decimated(frame: RGBDFrame, step: int) -> RGBDFrame:
    color = frame.color_rgb[::step, ::step] if frame.color_rgb is not None else None
    color_intrinsics = (_decimated_intrinsics(frame.color_intrinsics, step)
                        if frame.color_intrinsics is not None else None)
    return dataclasses.replace(frame, depth_raw=frame.depth_raw[::step, ::step],
                               depth_intrinsics=_decimated_intrinsics(frame.depth_intrinsics, step),
                               color_rgb=color, color_intrinsics=color_intrinsics)


def _decimated_params(params: SegmentationParams, step: int) -> SegmentationParams:
    area = step * step
    return dataclasses.replace(
        params, min_blob_px=max(1, params.min_blob_px // area), min_part_px=max(1, params.min_part_px // area),
        close_gaps_px=max(1, params.close_gaps_px // step) if params.close_gaps_px else 0,
        border_erosion_px=max(1, params.border_erosion_px // step) if params.border_erosion_px else 0,
        screen_stride_px=max(1, params.screen_stride_px // step),
    )


def check_recordings(recordings: Mapping[str, Recording], params: SegmentationParams | None = None,
                     workers: int = WORKERS) -> dict[str, Stillness]:
    """Check each camera's recording (first against last frame), by serial; recordings of one
    frame are not checked."""
    def check(recording: Recording) -> Stillness:
        frames = recording.frames()
        if len(frames) < 2:
            return Stillness(False, reason="a single frame")
        return check_stillness(frames[0], frames[-1], params)

    with ThreadPoolExecutor(workers, thread_name_prefix="stillness") as pool:
        return dict(zip(recordings, pool.map(check, recordings.values()), strict=True))


def motion_failures(outcomes: Mapping[str, Recording | CameraDeviceError],
                    checks: Mapping[str, Stillness]) -> dict[str, CameraDeviceError]:
    """When any camera saw the cube move, every camera's recording is replaced by an error (their
    frames show the cube at different places): the moved ones say what they saw, the others which
    cameras saw it. Empty when the cube stayed still."""
    moved = [serial for serial, check in checks.items() if check.moved]
    if not moved:
        return {}
    again = "capture again once it is still"
    seen = f"the cube moved during the capture (seen by cameras {', '.join(moved)}); {again}"
    return {
        serial: CameraDeviceError(serial, f"the cube moved during the capture: {checks[serial].describe()}; {again}"
                                  if serial in moved else seen)
        for serial, outcome in outcomes.items() if isinstance(outcome, Recording)
    }

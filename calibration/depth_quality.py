"""Depth quality of one frame, as Intel's Depth Quality Tool measures it, on the flat surface a camera sees.

Two of the tool's metrics need no target but a flat surface in view (a wall, the floor):

- *fill rate*: the share of depth pixels with a measurement (:func:`fill_rate`);
- *spatial noise*: the RMS distance of the surface's points to their fitted plane (here robustly, from
  the median absolute deviation, so the edge of a neighbouring surface does not count), and the same as a
  *subpixel RMS*: a stereo camera measures disparity ``d = f B / z`` (``f`` the depth focal length in
  pixels, ``B`` the stereo baseline), so a depth error ``dz`` at depth ``z`` is a disparity error
  ``f B dz / z^2`` pixels. Expressed that way the noise no longer grows with distance, and one
  threshold serves every camera and range: Intel quotes about 0.08 px for a D4xx on a textured
  surface; well above that, the camera needs its on-chip calibration or its lens and emitter looked at.

:func:`flat_surface` finds the largest plane of the depth image (Open3D RANSAC through
:func:`calibration.scene_planes.find_scene_planes`), with inliers within several times the noise a
D4xx should have at that depth, so a noisy camera's points still count while the rest of the scene
does not. A point at angle ``theta`` between the plane's normal and its ray is off the plane by
``dz |cos theta|`` for a depth error ``dz``; the subpixel RMS undoes that. A surface counts only when it
holds a good share of the image. One frame cannot tell a camera's warped depth from a curved surface:
a curtain's folds read as noise (6 cm deep folds at 1.5 m: about 0.2 px), and a camera much noisier
than the band (above about 0.3 px) reads lower than it is, though still above a doctor's threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.rgbd import INVALID_DEPTH_RAW, RGBDFrame
from calibration.scene_planes import ScenePlaneParams, find_scene_planes

DISPARITY_NOISE_PX = 0.08  # Intel's typical D4xx subpixel RMS on a textured surface with the emitter on
INLIER_SIGMAS = 5.0  # plane inliers within this many times the noise a D4xx should have at the surface's depth
MIN_THRESHOLD_M = 0.01
MAX_THRESHOLD_M = 0.10
MIN_SHARE = 0.2  # a flat surface holds at least this share of the valid depth pixels sampled
MIN_POINTS = 300
MAX_PLANES = 3  # the largest of these seen at most MAX_ANGLE_DEG off the camera's axis
MAX_ANGLE_DEG = 70.0  # seen more obliquely, a surface's points spread along their rays (the floor far away)
SAMPLE_POINTS = 4000
RANSAC_ITERATIONS = 300
MAX_DEPTH_M = 6.0
MAD_TO_RMS = 1.4826
# Depth edges (flying pixels between a near and a far surface) span a large share of the depth; a noisy
# camera's neighbouring pixels differ by several of its sigmas, which a tight edge test would throw away
# with the very surface that shows the noise (a 3 x 3 window spans ~3 sigma: 10 % of the depth at 4 x a
# D4xx's typical noise at 2 m).
EDGE_JUMP = 0.25


@dataclass(frozen=True, slots=True)
class FlatSurface:
    """The largest flat surface of one depth frame: its median depth (m), the share of the sampled valid
    pixels on it (0-1), the angle between its normal and the camera's axis (deg), the robust RMS distance
    of its points to the plane (m), what a D4xx with :data:`DISPARITY_NOISE_PX` would give there (m), and the
    noise as disparity: the Depth Quality Tool's subpixel RMS (px)."""

    depth_m: float
    share: float
    angle_deg: float
    rms_m: float
    expected_rms_m: float
    subpixel_rms_px: float
    points: int


def fill_rate(depth_raw: np.ndarray) -> float:
    """Share (0-1) of depth pixels with a measurement (neither 0 nor the saturated 65535)."""
    depth = np.asarray(depth_raw)
    if depth.size == 0:
        return 0.0
    return float(np.count_nonzero((depth != 0) & (depth != INVALID_DEPTH_RAW)) / depth.size)


def disparity_noise_m(depth_m: np.ndarray | float, focal_px: float, baseline_m: float,
                      disparity_px: float = DISPARITY_NOISE_PX) -> np.ndarray | float:
    """Depth noise (m) at ``depth_m`` of a stereo camera whose disparity is off by ``disparity_px`` RMS."""
    return np.square(depth_m) * disparity_px / (focal_px * baseline_m)


def flat_surface(frame: RGBDFrame, baseline_m: float, rng: np.random.Generator) -> FlatSurface | None:
    """The largest flat surface ``frame``'s depth sees (module docstring), or None when none holds
    :data:`MIN_SHARE` of the image. ``baseline_m`` is the camera's stereo baseline (m)."""
    depth_m = frame.depth_m
    valid = depth_m[(depth_m > 0) & (depth_m <= MAX_DEPTH_M)]
    if len(valid) < MIN_POINTS:
        return None
    intrinsics = frame.depth_intrinsics
    focal_px = min(intrinsics.fx, intrinsics.fy)
    threshold = float(np.clip(INLIER_SIGMAS * disparity_noise_m(float(np.median(valid)), focal_px, baseline_m),
                              MIN_THRESHOLD_M, MAX_THRESHOLD_M))
    params = ScenePlaneParams(max_planes=MAX_PLANES, sample_points=SAMPLE_POINTS, ransac_iterations=RANSAC_ITERATIONS,
                              distance_threshold_m=threshold, min_inlier_fraction=MIN_SHARE,
                              max_points_per_plane=SAMPLE_POINTS, cube_margin_px=0, max_depth_m=MAX_DEPTH_M,
                              edge_jump=EDGE_JUMP)
    planes = find_scene_planes(depth_m, intrinsics, np.zeros(depth_m.shape, dtype=bool), params, rng)
    sampled = min(SAMPLE_POINTS, len(valid))
    for plane in planes:  # largest first; a surface seen edge-on is no measure of the noise
        if len(plane.points) >= MIN_POINTS and _angle_deg(plane.normal) <= MAX_ANGLE_DEG:
            return _surface(plane.points, plane.normal, plane.offset_m, plane.inliers / sampled, intrinsics,
                            baseline_m)
    return None


def _angle_deg(normal: np.ndarray) -> float:
    """Angle (deg) between a plane's normal and the camera's axis."""
    return math.degrees(math.acos(min(1.0, abs(float(normal[2])))))


def _surface(points: np.ndarray, normal: np.ndarray, offset_m: float, share: float, intrinsics: Intrinsics,
             baseline_m: float) -> FlatSurface:
    focal_px = min(intrinsics.fx, intrinsics.fy)
    angle_deg = _angle_deg(normal)
    distances = points @ normal - offset_m
    rays = points / np.linalg.norm(points, axis=1, keepdims=True)
    cosines = np.abs(rays @ normal)
    depth = points[:, 2]
    depth_error = distances / cosines  # along each point's ray, as the camera measured it
    subpixel = focal_px * baseline_m * depth_error / np.square(depth)
    expected = disparity_noise_m(depth, focal_px, baseline_m) * cosines
    return FlatSurface(
        depth_m=float(np.median(depth)), share=float(share), angle_deg=angle_deg, rms_m=robust_rms(distances),
        expected_rms_m=float(np.sqrt(np.mean(np.square(expected)))), subpixel_rms_px=robust_rms(subpixel),
        points=len(points),
    )


def robust_rms(values: np.ndarray) -> float:
    """The RMS of the bulk of ``values``, from their median absolute deviation (a normal's RMS is 1.4826 MAD):
    the points of a neighbouring surface within the inlier band do not inflate it."""
    values = np.asarray(values, dtype=np.float64)
    return float(MAD_TO_RMS * np.median(np.abs(values - np.median(values))))

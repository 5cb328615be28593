"""The cube's point cloud with per-point normals (paper, sections 3.3-3.4), in the depth sensor's frame.

A capture is a short burst per camera; the per-pixel median of the burst removes most temporal
depth noise and the flickering pixels at silhouettes before anything is lifted to 3D.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from calibration.camera_model import depth_image_to_points
from calibration.errors import CalibrationError
from calibration.rgbd import INVALID_DEPTH_RAW, RGBDFrame

MIN_POINTS_FOR_NORMALS = 3  # a plane through fewer points has no defined normal
CAMERA_CENTRE = np.zeros(3)  # the depth sensor's origin, where every normal must point to
NORMAL_NEIGHBOURS = 20  # ~ a 10 mm patch at 1 m: smooths 1 mm noise, blurs edges little
SORTING_NETWORK_MAX_FRAMES = 16  # beyond it the network's F^2 / 2 image operations cost more than a sort


@dataclass(frozen=True, slots=True)
class PointCloudParams:
    """How the cube region becomes a point cloud.

    ``voxel_size_m`` bounds the point count for speed (None keeps every pixel); normals come from
    the ``normal_neighbours`` nearest points; a burst pixel counts only if at least
    ``median_min_valid_fraction`` of the frames measured it.
    """

    voxel_size_m: float | None = 0.004  # a D415 depth pixel at 2.6 m; a booth cube at 1-1.6 m keeps 8-15k points
    normal_neighbours: int = NORMAL_NEIGHBOURS
    median_min_valid_fraction: float = 0.5  # pixels seen in only a minority of frames are flicker

    def __post_init__(self) -> None:
        if self.voxel_size_m is not None and not self.voxel_size_m > 0:
            raise CalibrationError(f"point cloud: voxel_size_m={self.voxel_size_m} must be > 0 or None")
        if self.normal_neighbours < MIN_POINTS_FOR_NORMALS:
            raise CalibrationError(
                f"point cloud: normal_neighbours={self.normal_neighbours} < {MIN_POINTS_FOR_NORMALS}"
            )
        if not 0 <= self.median_min_valid_fraction <= 1:
            raise CalibrationError(
                f"point cloud: median_min_valid_fraction={self.median_min_valid_fraction} not in [0, 1]"
            )


@dataclass(frozen=True, slots=True, eq=False)
class CubeCloud:
    """Cube points (N, 3) and unit normals (N, 3) in the depth sensor's frame, metres.

    Normals point towards the camera. ``mask_pixels`` is the number of mask pixels with depth,
    before downsampling.
    """

    points: np.ndarray
    normals: np.ndarray
    mask_pixels: int

    def __len__(self) -> int:
        return len(self.points)


def median_depth(frames: Sequence[RGBDFrame], min_valid_fraction: float = 0.5) -> np.ndarray:
    """Per-pixel median of the valid (non-zero) depths of a burst of frames from one camera.

    Returns ``depth_raw`` (H, W) uint16 in the frames' depth units; 0 where fewer than
    ``min_valid_fraction`` of the frames (and at least one) measured the pixel. Saturated values
    (``INVALID_DEPTH_RAW``) count as no data. Raises
    :class:`CalibrationError` if the frames differ in image size or depth scale.
    """
    if not frames:
        raise CalibrationError("median depth: no frames")
    first = frames[0]
    if first.depth_raw.dtype != np.uint16:
        raise CalibrationError(f"median depth: depth_raw must be uint16, got {first.depth_raw.dtype}")
    for frame in frames[1:]:
        same_format = frame.depth_raw.shape == first.depth_raw.shape and frame.depth_raw.dtype == np.uint16
        if not same_format or frame.depth_scale != first.depth_scale:
            raise CalibrationError(
                f"median depth: frames differ ({frame.depth_raw.shape} at {frame.depth_scale} m/unit "
                f"vs {first.depth_raw.shape} at {first.depth_scale} m/unit)"
            )
    stack = np.stack([frame.depth_raw for frame in frames])
    stack[stack == INVALID_DEPTH_RAW] = 0  # saturated is no data too
    if len(frames) == 1:
        return stack[0]
    # Sorting puts the zeros (no data) first, so the valid values of each pixel are the tail.
    _sort_frames(stack)
    count = len(frames)
    valid = np.count_nonzero(stack, axis=0)
    low = np.clip(count - valid + (valid - 1) // 2, 0, count - 1)
    high = np.clip(count - valid + valid // 2, 0, count - 1)
    lower = np.take_along_axis(stack, low[None], axis=0)[0].astype(np.uint32)
    upper = np.take_along_axis(stack, high[None], axis=0)[0].astype(np.uint32)
    median = ((lower + upper + 1) // 2).astype(np.uint16)
    enough = valid >= max(1, min_valid_fraction * count)
    return np.where(enough, median, 0).astype(np.uint16)


def _sort_frames(stack: np.ndarray) -> None:
    """Sort a burst (F, H, W) along its frames axis in place. A short burst goes through an odd-even
    transposition network of whole-image min/max: for 4 frames of 848 x 480 that took 1 ms where
    ``np.sort(axis=0)``, striding across images, took 19 ms."""
    count = len(stack)
    if count > SORTING_NETWORK_MAX_FRAMES:
        stack.sort(axis=0)
        return
    for round_index in range(count):
        for i in range(round_index % 2, count - 1, 2):
            low = np.minimum(stack[i], stack[i + 1])
            np.maximum(stack[i], stack[i + 1], out=stack[i + 1])
            stack[i] = low


def cube_point_cloud(
    frame: RGBDFrame,
    mask: np.ndarray,
    depth_scale_factor: float = 1.0,
    params: PointCloudParams | None = None,
) -> CubeCloud:
    """Lift the masked depth pixels of ``frame`` to points with normals.

    ``mask`` (H, W) bool in depth pixels; ``depth_scale_factor`` multiplies every depth (a
    per-camera scale correction, 1 = none). Normals are estimated by Open3D from the
    ``params.normal_neighbours`` nearest points and oriented towards the camera.
    """
    params = params or PointCloudParams()
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != frame.depth_raw.shape:
        raise CalibrationError(f"point cloud: mask {mask.shape} does not match depth image {frame.depth_raw.shape}")
    if not depth_scale_factor > 0:
        raise CalibrationError(f"point cloud: depth_scale_factor={depth_scale_factor} must be > 0")
    points, _ = depth_image_to_points(frame.depth_intrinsics, frame.depth_m * depth_scale_factor, mask)
    mask_pixels = len(points)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if params.voxel_size_m is not None and mask_pixels > 0:
        cloud = cloud.voxel_down_sample(params.voxel_size_m)
    if len(cloud.points) < MIN_POINTS_FOR_NORMALS:
        empty = np.zeros((0, 3))
        return CubeCloud(empty, empty.copy(), mask_pixels)
    points = np.asarray(cloud.points).copy()
    return CubeCloud(points, estimate_normals(points, params.normal_neighbours), mask_pixels)


def estimate_normals(points: np.ndarray, neighbours: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unit normals (N, 3) of points (N, 3) in a camera frame, from their ``neighbours`` nearest
    points (Open3D, KD-tree + PCA), oriented towards the camera at the origin."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < MIN_POINTS_FOR_NORMALS:
        raise CalibrationError(f"normals: need points of shape (N >= {MIN_POINTS_FOR_NORMALS}, 3), got {points.shape}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=neighbours))
    cloud.orient_normals_towards_camera_location(CAMERA_CENTRE)
    return np.asarray(cloud.normals).copy()

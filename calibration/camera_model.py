"""Pinhole camera model with the RealSense distortion models, as librealsense defines them.

Pixel coordinates follow librealsense: pixel ``(u, v)`` is column ``u``, row ``v``, and integer
coordinates are pixel centres. Camera frames are x right, y down, z forward, in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from calibration.errors import CalibrationError

UNDISTORT_ITERATIONS = 10  # librealsense's own count for iterative Brown-Conrady inversion


class Distortion(StrEnum):
    """Lens distortion models that RealSense devices report (``rs2_distortion``)."""

    NONE = "none"
    MODIFIED_BROWN_CONRADY = "modified_brown_conrady"
    INVERSE_BROWN_CONRADY = "inverse_brown_conrady"
    BROWN_CONRADY = "brown_conrady"
    KANNALA_BRANDT4 = "kannala_brandt4"
    FTHETA = "ftheta"


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """One stream's intrinsics: image size in pixels, focal lengths and principal point in pixels.

    ``coeffs`` are the five librealsense coefficients ``(k1, k2, p1, p2, k3)`` for the
    Brown-Conrady family.
    """

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: Distortion = Distortion.NONE
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"intrinsics: image size {self.width}x{self.height} is not positive")
        if not (self.fx > 0 and self.fy > 0):
            raise CalibrationError(f"intrinsics: focal lengths fx={self.fx}, fy={self.fy} must be > 0")
        if len(self.coeffs) != 5:
            raise CalibrationError(f"intrinsics: expected 5 distortion coefficients, got {len(self.coeffs)}")

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name of the camera matrix
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    @property
    def horizontal_fov_deg(self) -> float:
        """Horizontal field of view in degrees (ignoring distortion)."""
        return float(np.degrees(2 * np.arctan2(self.width / 2, self.fx)))

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Column and row coordinates of every pixel centre, each of shape (height, width)."""
        return np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))


def _distort(x: np.ndarray, y: np.ndarray, coeffs: tuple[float, ...], modified: bool) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    if modified:
        # librealsense's "modified" model applies the tangential term to the radially scaled point
        x, y = x * f, y * f
        return x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)


def _undistort_iterative(x: np.ndarray, y: np.ndarray, coeffs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = coeffs
    xu, yu = x.copy(), y.copy()
    for _ in range(UNDISTORT_ITERATIONS):
        r2 = xu * xu + yu * yu
        icdist = 1 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2 * p1 * xu * yu + p2 * (r2 + 2 * xu * xu)
        dy = 2 * p2 * xu * yu + p1 * (r2 + 2 * yu * yu)
        xu, yu = (x - dx) * icdist, (y - dy) * icdist
    return xu, yu


def _has_distortion(intrinsics: Intrinsics) -> bool:
    return intrinsics.model is not Distortion.NONE and any(c != 0.0 for c in intrinsics.coeffs)


def project(intrinsics: Intrinsics, points: np.ndarray) -> np.ndarray:
    """Project camera-frame points (N, 3) in metres to pixel coordinates (N, 2).

    Points at or behind the camera (z <= 0) give NaN pixels.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CalibrationError(f"project: points must have shape (N, 3), got {points.shape}")
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(z > 0, points[:, 0] / z, np.nan)
        y = np.where(z > 0, points[:, 1] / z, np.nan)
    if _has_distortion(intrinsics):
        if intrinsics.model in (Distortion.MODIFIED_BROWN_CONRADY, Distortion.BROWN_CONRADY):
            x, y = _distort(x, y, intrinsics.coeffs, modified=intrinsics.model is Distortion.MODIFIED_BROWN_CONRADY)
        elif intrinsics.model is Distortion.INVERSE_BROWN_CONRADY:
            x, y = _undistort_iterative(x, y, intrinsics.coeffs)
        else:
            raise CalibrationError(f"project: distortion model {intrinsics.model} is not supported")
    return np.column_stack([x * intrinsics.fx + intrinsics.ppx, y * intrinsics.fy + intrinsics.ppy])


def deproject(intrinsics: Intrinsics, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Lift pixels (N, 2) with their depths (N,) in metres to camera-frame points (N, 3) in metres."""
    pixels = np.asarray(pixels, dtype=np.float64)
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise CalibrationError(f"deproject: pixels must have shape (N, 2), got {pixels.shape}")
    if depth_m.shape != (pixels.shape[0],):
        raise CalibrationError(f"deproject: depth must have shape ({pixels.shape[0]},), got {depth_m.shape}")
    x = (pixels[:, 0] - intrinsics.ppx) / intrinsics.fx
    y = (pixels[:, 1] - intrinsics.ppy) / intrinsics.fy
    if _has_distortion(intrinsics):
        if intrinsics.model is Distortion.INVERSE_BROWN_CONRADY:
            x, y = _distort(x, y, intrinsics.coeffs, modified=False)
        elif intrinsics.model in (Distortion.BROWN_CONRADY, Distortion.MODIFIED_BROWN_CONRADY):
            x, y = _undistort_iterative(x, y, intrinsics.coeffs)
        else:
            raise CalibrationError(f"deproject: distortion model {intrinsics.model} is not supported")
    return np.column_stack([x * depth_m, y * depth_m, depth_m])


def depth_image_to_points(
    intrinsics: Intrinsics, depth_m: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lift a depth image (H, W) in metres to points (N, 3), keeping valid (> 0) pixels in ``mask``.

    Returns the points and their pixel coordinates (N, 2) as (column, row).
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise CalibrationError(
            f"depth image shape {depth_m.shape} does not match intrinsics {intrinsics.height}x{intrinsics.width}"
        )
    keep = depth_m > 0
    if mask is not None:
        keep &= mask
    rows, cols = np.nonzero(keep)
    pixels = np.column_stack([cols, rows]).astype(np.float64)
    return deproject(intrinsics, pixels, depth_m[rows, cols]), pixels

"""What a calibration produces: per-camera extrinsics, what could not be calibrated and why, and how.

Everything the extrinsics document (DESIGN.md section 3) needs is here; ``service/`` converts it.
Transforms follow the contract: ``T_reference_from_camera`` (4, 4) maps a point in the camera's
depth frame (metres) into the reference camera's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import DepthCorrection
from calibration.metrics import Table1
from calibration.observation import RejectedObservation


@dataclass(frozen=True, slots=True, eq=False)
class CameraCalibration:
    """One calibrated camera.

    ``row``, ``col`` are 1-based as in booth.toml. ``depth_scale`` is the factor the feature
    extraction applied to the camera's depth (1.0 unless booth.toml sets one). ``residual_mm`` /
    ``residual_deg``: mean over the camera's inlier observations of the mean face-centre distance /
    normal angle to the other cameras' cubes at the same position (None if it shared no inlier
    position). ``observations`` counts its inlier observations, taken at ``positions``.
    """

    serial: str
    row: int
    col: int
    T_reference_from_camera: np.ndarray
    depth_scale: float
    residual_mm: float | None
    residual_deg: float | None
    observations: int
    positions: tuple[str, ...]
    # Added by the global method (None / "unchecked" for methods that do not estimate them):
    # the estimated depth correction, applied on top of ``depth_scale``; the formal 1-sigma pose
    # uncertainty from the Jacobian; the held-out error (cube centre distance and rotation angle to
    # the other cameras at positions left out of the solve, RMS: its consistency); the pose error those
    # disagreements predict (camera centre mm, rotation deg; a 2-sigma bound); and the verdict
    # ("ok" | "weak" | "failed") with its reason.
    depth_correction: DepthCorrection | None = None
    uncertainty_deg: float | None = None
    uncertainty_mm: float | None = None
    heldout_mm: float | None = None
    heldout_deg: float | None = None
    predicted_mm: float | None = None
    predicted_deg: float | None = None
    verdict: str = "unchecked"
    verdict_reason: str = ""

    @property
    def total_depth_scale(self) -> float:
        """The factor that takes recorded depth to true depth (booth.toml's factor times the estimate)."""
        return self.depth_scale * (self.depth_correction.scale if self.depth_correction is not None else 1.0)


@dataclass(frozen=True, slots=True)
class UncalibratedCamera:
    """A camera of the booth that got no transform, with a reason an operator can act on."""

    serial: str
    row: int
    col: int
    reason: str


@dataclass(frozen=True, slots=True)
class OutlierObservation:
    """An observation left out because it disagrees with the other cameras at its position.

    ``distance_mm`` / ``angle_deg``: its median cube-centre distance / rotation angle to the others.
    """

    serial: str
    position: str
    reason: str
    distance_mm: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class GraphLink:
    """One camera pair used to place cameras: ``child``'s frame estimated in ``parent``'s.

    ``stage`` is ``"intra_row"`` or ``"inter_row"``; ``inliers`` / ``outliers`` are the shared
    positions RANSAC kept / dropped; ``error`` is the paper's ``alpha * distance + beta * angle``
    (see ``GraphParams``) after Procrustes over the inliers, with its parts in mm and deg.
    """

    stage: str
    parent: str
    child: str
    inliers: tuple[str, ...]
    outliers: tuple[str, ...]
    error: float
    distance_mm: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class ResolvedSymmetry:
    """Which cube rotation puts one observation into its position's common face labelling.

    ``T_reference_from_camera @ camera_from_cube @ S`` with ``S = rotation`` is the same cube pose
    for every camera at ``position``; the labelling is the booth reference camera's where it saw
    the position, else the first camera's (booth order) that did.
    """

    serial: str
    position: str
    index: int

    @property
    def rotation(self) -> np.ndarray:
        """``S`` (3, 3), acting in the cube frame."""
        return cube_rotations()[self.index]


@dataclass(frozen=True, slots=True, eq=False)
class CubePose:
    """The cube at one position in the reference frame: mean of its inlier cameras' resolved poses.

    ``T_reference_from_cube`` (4, 4) in the common labelling; ``serials`` the cameras averaged.
    """

    position: str
    T_reference_from_cube: np.ndarray
    serials: tuple[str, ...]


@dataclass(frozen=True, slots=True, eq=False)
class SharedPlane:
    """A plane of the booth (floor, wall) several cameras saw, as the global solve fitted it.

    ``normal`` (3,) unit and ``offset_m`` in the reference frame (``normal . p = offset_m``; the
    normal points to the side the cameras are on); ``serials`` the cameras whose points of it
    entered the solve; ``points`` how many; ``rms_mm`` their RMS distance to it (sensor units).
    """

    normal: np.ndarray
    offset_m: float
    serials: tuple[str, ...]
    points: int
    rms_mm: float


@dataclass(frozen=True, slots=True, eq=False)
class RejectedPlane:
    """A large plane outside the cube that the global solve left out, with the reason.

    ``normal`` (3,) unit and ``offset_m`` in the reference frame as the starting poses place it
    (``normal . p = offset_m``); ``serials`` the cameras and ``observations`` how many of their
    views of it were left out; ``reason`` says what showed it is not a plane to trust (not flat,
    moved between captures, cameras disagree), see ``calibration.scene_planes``.
    """

    normal: np.ndarray
    offset_m: float
    serials: tuple[str, ...]
    observations: int
    reason: str


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationResult:
    """A whole booth's calibration by one method (``"paper"`` for the graph method).

    ``cameras`` in booth order (rows top first, then columns); every camera of the booth is in
    exactly one of ``cameras`` and ``uncalibrated``. ``rejected`` are observations that never
    reached the solver (from feature extraction, or malformed); ``outliers`` were observations
    that reached it but disagreed. ``links`` is the tree that placed each camera and
    ``row_references`` each row's reference camera (None for a row without one). ``symmetries``
    (every valid observation of a calibrated camera, outliers included) and ``cube_poses`` (inliers
    only) give consistent cube poses for a later refinement. ``positions`` are all
    positions with at least one observation; ``edge_m`` the cube edge used. ``scene_planes``: the
    floor and walls the global solve used as shared planes (empty for the paper's method);
    ``rejected_planes`` those it left out because they failed the flatness or consistency checks.
    """

    method: str
    reference_camera: str
    cameras: tuple[CameraCalibration, ...]
    uncalibrated: tuple[UncalibratedCamera, ...]
    rejected: tuple[RejectedObservation, ...]
    outliers: tuple[OutlierObservation, ...]
    metrics: Table1
    links: tuple[GraphLink, ...]
    row_references: tuple[str | None, ...]
    symmetries: tuple[ResolvedSymmetry, ...]
    cube_poses: tuple[CubePose, ...]
    positions: tuple[str, ...]
    edge_m: float
    scene_planes: tuple[SharedPlane, ...] = ()
    rejected_planes: tuple[RejectedPlane, ...] = ()

    @property
    def transforms(self) -> dict[str, np.ndarray]:
        """``T_reference_from_camera`` (4, 4) per calibrated serial."""
        return {camera.serial: camera.T_reference_from_camera for camera in self.cameras}

    def camera(self, serial: str) -> CameraCalibration:
        """The calibration of camera ``serial`` (KeyError if it was not calibrated)."""
        for camera in self.cameras:
            if camera.serial == serial:
                return camera
        raise KeyError(serial)

    def symmetry_index(self, serial: str, position: str) -> int:
        """The resolved symmetry index of one observation (KeyError if it has none)."""
        for symmetry in self.symmetries:
            if symmetry.serial == serial and symmetry.position == position:
                return symmetry.index
        raise KeyError((serial, position))

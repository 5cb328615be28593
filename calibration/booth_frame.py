"""The booth frame: a floor-aligned frame beside the reference camera's (issue 5, item 5).

Every calibrated camera's floor points (its observations' scene planes, corrected with its depth
correction and placed with its ``T_reference_from_camera``) are fitted with one plane in the
reference frame. The booth frame then has

- z: the floor's normal, pointing up (towards the cameras);
- origin: on the floor, under the centre of the cameras' positions (their mean, projected);
- x: from the origin towards the reference camera's position projected onto the floor (the
  reference camera's pillar);
- y: z cross x (right-handed); metres.

Which plane is the floor: among the planes several cameras saw (``calibration.scene_planes``), the
ones facing up, up being from the booth's bottom row of cameras to its top row, and of those the
lowest (the one the cameras stand highest above); a box or a step on the floor is higher, a
ceiling faces down.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.metrics import M_TO_MM
from calibration.observation import CubeObservation
from calibration.scene_planes import ScenePlane, fit_plane, pixel_uv, screen_planes
from calibration.transforms import apply_transform, check_transform, invert_transform, make_transform

DESCRIPTION = (
    "z up: the normal of the floor plane fitted to every calibrated camera's floor points; origin on the floor "
    "under the centre of the camera positions; x towards the reference camera's position projected onto the "
    "floor; y = z cross x; metres"
)
MIN_UP_COS = np.cos(np.radians(45.0))  # a floor is within 45 deg of the rows' up; walls are at 90 deg
MIN_LEVER_M = 0.05  # the reference camera must stand this far from the booth's centre to give x a direction
MAX_POINTS_PER_CAMERA = 2000  # floor points per camera in the fit: each camera weighs the same


@dataclass(frozen=True, slots=True, eq=False)
class BoothFrame:
    """The booth frame (see the module docstring).

    ``T_booth_from_reference`` (4, 4) maps reference-frame points (metres) into the booth frame;
    ``floor_rms_mm`` the RMS distance of every used floor point to the common floor;
    ``cameras`` whose floor points were used, with each one's RMS distance in ``camera_floor_mm``
    (a camera whose floor sits apart from the others' is off in tilt, height or depth scale).
    """

    T_booth_from_reference: np.ndarray
    floor_rms_mm: float
    cameras: tuple[str, ...]
    camera_floor_mm: dict[str, float]

    def in_booth(self, reference_from_camera: np.ndarray) -> np.ndarray:
        """``T_booth_from_camera`` (4, 4) of a camera from its ``T_reference_from_camera``."""
        return self.T_booth_from_reference @ np.asarray(reference_from_camera, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form (the extrinsics document's ``booth_frame``)."""
        return {
            "T_booth_from_reference": self.T_booth_from_reference.tolist(),
            "floor_rms_mm": self.floor_rms_mm,
            "cameras": list(self.cameras),
            "camera_floor_mm": dict(self.camera_floor_mm),
            "description": DESCRIPTION,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BoothFrame:
        """Inverse of :meth:`to_dict`; ``CalibrationError`` names a malformed transform."""
        transform = check_transform(data["T_booth_from_reference"], "booth_frame.T_booth_from_reference")
        floor = {str(k): float(v) for k, v in dict(data.get("camera_floor_mm", {})).items()}
        return cls(transform, float(data["floor_rms_mm"]), tuple(str(s) for s in data.get("cameras", ())), floor)


def _corrected(plane: ScenePlane, correction: DepthCorrection | None, intrinsics: Intrinsics | None) -> np.ndarray:
    """A plane's points (N, 3), metres, camera frame, with the camera's depth correction applied."""
    if correction is None:
        return plane.points
    factors = correction.factors(pixel_uv(plane.pixels, intrinsics)) if intrinsics is not None else correction.scale
    return plane.points * np.reshape(factors, (-1, 1))


def _up_hint(transforms: Mapping[str, np.ndarray], rows: Sequence[Sequence[str]]) -> np.ndarray:
    """Unit direction (3,) from the bottom row's cameras to the top row's (row 1 is the top)."""
    centres = [
        np.mean([transforms[s][:3, 3] for s in row if s in transforms], axis=0)
        for row in rows
        if any(s in transforms for s in row)
    ]
    if len(centres) < 2:
        raise CalibrationError("booth frame: needs calibrated cameras in two rows to tell up from down")
    up = centres[0] - centres[-1]
    return up / np.linalg.norm(up)


def booth_frame(
    observations: Sequence[CubeObservation],
    transforms: Mapping[str, np.ndarray],
    corrections: Mapping[str, DepthCorrection],
    intrinsics: Mapping[str, Intrinsics],
    rows: Sequence[Sequence[str]],
    rng: np.random.Generator | None = None,
) -> BoothFrame:
    """The booth frame of a calibration (see the module docstring).

    ``observations`` carry the scene planes (camera frames, metres); ``transforms`` serial ->
    ``T_reference_from_camera`` (4, 4) of the calibrated cameras (one of them the reference, at
    identity); ``corrections`` serial -> the depth correction the calibration estimated (missing:
    none); ``intrinsics`` serial -> depth intrinsics (for the depth field); ``rows`` serials per row,
    top row first. ``rng`` subsamples each camera's floor points (seeded default). Raises
    ``CalibrationError`` when no floor is found or up cannot be told.
    """
    rng = rng or np.random.default_rng(0)
    up = _up_hint(transforms, rows)
    scales = {serial: correction.scale for serial, correction in corrections.items()}
    centroid = np.mean([pose[:3, 3] for pose in transforms.values()], axis=0)
    candidates = []
    # Only what passes the flatness and consistency checks: a floor with a step or a mat is no datum.
    for group in screen_planes(observations, transforms, scales).groups:
        points = {
            serial: apply_transform(
                transforms[serial],
                np.concatenate([_corrected(p, corrections.get(serial), intrinsics.get(serial)) for p in own]),
            )
            for serial, own in group.items()
        }
        centres = np.array([transforms[serial][:3, 3] for serial in group])
        normal, offset, _ = fit_plane(np.concatenate(list(points.values())), centres.mean(axis=0))
        if normal @ up >= MIN_UP_COS:
            candidates.append((float(normal @ centroid - offset), points))
    if not candidates:
        raise CalibrationError(
            "booth frame: no floor found (no plane facing up that two or more calibrated cameras saw)"
        )
    _, floor_points = max(candidates, key=lambda candidate: candidate[0])
    sampled = {
        serial: points[np.sort(rng.choice(len(points), MAX_POINTS_PER_CAMERA, replace=False))]
        if len(points) > MAX_POINTS_PER_CAMERA
        else points
        for serial, points in sorted(floor_points.items())
    }
    normal, offset, rms = fit_plane(np.concatenate(list(sampled.values())), centroid)
    centres = np.array([pose[:3, 3] for pose in transforms.values()])
    projected = centres - np.outer(centres @ normal - offset, normal)
    origin = projected.mean(axis=0)
    # The reference camera sits at the reference frame's origin: its foot on the floor is offset * normal.
    toward = offset * normal - origin
    if np.linalg.norm(toward) < MIN_LEVER_M:
        raise CalibrationError("booth frame: the reference camera stands at the booth's centre; x is undefined")
    x_axis = toward / np.linalg.norm(toward)
    reference_from_booth = make_transform(np.column_stack([x_axis, np.cross(normal, x_axis), normal]), origin)
    camera_floor_mm = {
        serial: float(np.sqrt(np.mean((points @ normal - offset) ** 2)) * M_TO_MM) for serial, points in sampled.items()
    }
    return BoothFrame(invert_transform(reference_from_booth), rms * M_TO_MM, tuple(sampled), camera_floor_mm)

"""The extrinsics document (DESIGN.md section 3): what ``booth calibrate --out`` writes and the API serves.

This is a stable contract other systems parse: pydantic models validate it in both directions.
Exports (the paper's ``calibrationFile.cfg``) are derived from it. ``booth calibrate --frame booth``
adds the optional floor-aligned booth frame (``calibration.booth_frame``): a top-level
``booth_frame`` and per camera ``T_booth_from_camera``; both keys are absent otherwise, and
``T_reference_from_camera`` stays what it always is.

What reconstruction software needs besides the poses comes from the recordings the calibration
used, per camera, as optional keys (absent in documents made before them): ``depth_intrinsics``
and ``color_intrinsics`` (size, fx, fy, ppx, ppy, librealsense's distortion model and its five
coefficients), ``T_color_from_depth`` (the depth-to-colour extrinsic) and ``depth_units_m``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
)

from calibration.booth_frame import BoothFrame
from calibration.camera_model import Distortion, Intrinsics
from calibration.errors import CalibrationError
from calibration.metrics import GroupMetrics, Table1
from calibration.result import CalibrationResult
from calibration.transforms import check_transform
from cameras.recording import SensorCalibration

DOCUMENT_UNITS = "metres"
REFERENCE_FRAME, BOOTH_FRAME = "reference", "booth"
FRAMES = (REFERENCE_FRAME, BOOTH_FRAME)  # what `booth calibrate/export --frame` take


OPTIONAL_CAMERA_KEYS = ("T_booth_from_camera", "depth_intrinsics", "color_intrinsics", "T_color_from_depth",
                        "depth_units_m")  # absent, not null, when unknown: older readers see the keys they know


def _rigid_matrix(matrix: list[list[float]], name: str) -> list[list[float]]:
    try:
        check_transform(matrix, name)
    except CalibrationError as error:
        raise ValueError(str(error)) from error
    return matrix


class BoothFrameEntry(BaseModel):
    """The optional floor-aligned booth frame: ``T_booth_from_reference`` maps reference-frame points
    into it; ``floor_rms_mm`` is how far the cameras' floor points lie from the common floor,
    ``camera_floor_mm`` the same per camera, ``cameras`` those whose floor was used;
    ``description`` says how the axes are defined."""

    model_config = ConfigDict(extra="allow")

    T_booth_from_reference: list[list[float]]
    floor_rms_mm: float
    cameras: list[str] = []
    camera_floor_mm: dict[str, float] = {}
    description: str = ""

    @field_validator("T_booth_from_reference")
    @classmethod
    def _rigid(cls, matrix: list[list[float]]) -> list[list[float]]:
        return _rigid_matrix(matrix, "T_booth_from_reference")

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.T_booth_from_reference, dtype=np.float64)


class IntrinsicsEntry(BaseModel):
    """One stream's intrinsics as librealsense reports them: image ``width`` x ``height`` (pixels),
    focal lengths ``fx``, ``fy`` and principal point ``ppx``, ``ppy`` in pixels (pixel (u, v) is
    column u, row v; integer coordinates are pixel centres), the distortion ``model``
    (``rs2_distortion`` name, e.g. "brown_conrady", "inverse_brown_conrady", "none") and its five
    ``coeffs`` (k1, k2, p1, p2, k3)."""

    model_config = ConfigDict(extra="allow")

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    ppx: float
    ppy: float
    model: Distortion = Distortion.NONE
    coeffs: list[float] = Field(default=[0.0] * 5, min_length=5, max_length=5)

    @classmethod
    def of(cls, intrinsics: Intrinsics) -> IntrinsicsEntry:
        return cls(width=intrinsics.width, height=intrinsics.height, fx=intrinsics.fx, fy=intrinsics.fy,
                   ppx=intrinsics.ppx, ppy=intrinsics.ppy, model=intrinsics.model, coeffs=list(intrinsics.coeffs))

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.ppx, self.ppy, self.model,
                          tuple(self.coeffs))  # type: ignore[arg-type]  # five, validated


class CameraExtrinsics(BaseModel):
    """One camera's entry: its pose in the reference camera's frame and how well it is known.

    ``depth_scale`` is the factor that takes the camera's recorded depth to true depth (booth.toml's
    fixed factor times the global method's estimate). The global method adds ``depth_correction``
    (``DepthCorrection.to_dict``: the scale it estimated on top of booth.toml's factor and the smooth
    field over the image, whose formula it states), the formal 1-sigma ``uncertainty_deg`` /
    ``uncertainty_mm``, the ``heldout_mm`` / ``heldout_deg`` error on positions left out of the
    solve (consistency), the ``predicted_mm`` / ``predicted_deg`` pose accuracy those held-out
    positions imply (camera centre, rotation; a 2-sigma bound), and ``verdict`` ("ok", "weak",
    "failed"; "unchecked" for the paper method) with its ``verdict_reason``. ``T_booth_from_camera``
    (only with a booth frame): the pose in the booth frame.
    """

    model_config = ConfigDict(extra="allow")

    serial: str
    row: int = Field(ge=1)
    col: int = Field(ge=1)
    T_reference_from_camera: list[list[float]]
    depth_scale: float = 1.0
    residual_mm: float | None = None
    residual_deg: float | None = None
    observations: int = Field(0, ge=0)
    depth_correction: dict[str, Any] | None = None
    uncertainty_deg: float | None = None
    uncertainty_mm: float | None = None
    heldout_mm: float | None = None
    heldout_deg: float | None = None
    predicted_mm: float | None = None
    predicted_deg: float | None = None
    verdict: str = "unchecked"
    verdict_reason: str = ""
    T_booth_from_camera: list[list[float]] | None = None
    depth_intrinsics: IntrinsicsEntry | None = None
    color_intrinsics: IntrinsicsEntry | None = None
    T_color_from_depth: list[list[float]] | None = None
    depth_units_m: float | None = Field(None, gt=0)

    @field_validator("T_reference_from_camera")
    @classmethod
    def _rigid(cls, matrix: list[list[float]]) -> list[list[float]]:
        return _rigid_matrix(matrix, "T_reference_from_camera")

    @field_validator("T_booth_from_camera", "T_color_from_depth")
    @classmethod
    def _rigid_optional(cls, matrix: list[list[float]] | None, info: ValidationInfo) -> list[list[float]] | None:
        return None if matrix is None else _rigid_matrix(matrix, str(info.field_name))

    @model_serializer(mode="wrap")
    def _without_absent_optional_keys(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # Documents without a booth frame or sensor data keep exactly the keys they always had.
        data = handler(self)
        for key in OPTIONAL_CAMERA_KEYS:
            if getattr(self, key) is None:
                data.pop(key, None)
        return data

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.T_reference_from_camera, dtype=np.float64)

    def sensors(self) -> SensorCalibration | None:
        """The camera's intrinsics, depth-to-colour extrinsic and depth units (None when the document
        does not carry its depth intrinsics and units: made before they were added)."""
        if self.depth_intrinsics is None or self.depth_units_m is None:
            return None
        color_from_depth = np.eye(4) if self.T_color_from_depth is None else np.asarray(self.T_color_from_depth)
        color = None if self.color_intrinsics is None else self.color_intrinsics.to_intrinsics()
        return SensorCalibration(self.depth_intrinsics.to_intrinsics(), color, color_from_depth, self.depth_units_m)


class ExtrinsicsDocument(BaseModel):
    """A whole calibration: every calibrated camera, the metrics and where it came from."""

    model_config = ConfigDict(extra="allow")

    version: int = Field(0, ge=0)
    created_at: str
    reference_camera: str
    units: str = DOCUMENT_UNITS
    method: str
    cameras: list[CameraExtrinsics]
    metrics: dict[str, Any] = {}
    source: dict[str, Any] = {}
    booth_frame: BoothFrameEntry | None = None

    @model_serializer(mode="wrap")
    def _without_absent_booth_frame(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        if self.booth_frame is None:
            data.pop("booth_frame", None)
        return data

    def camera(self, serial: str) -> CameraExtrinsics:
        for camera in self.cameras:
            if camera.serial == serial:
                return camera
        raise KeyError(serial)

    def sensors(self) -> dict[str, SensorCalibration]:
        """What the recordings said about each camera's sensors, for the cameras the document has it for."""
        found = {camera.serial: camera.sensors() for camera in self.cameras}
        return {serial: sensors for serial, sensors in found.items() if sensors is not None}

    def transforms(self) -> dict[str, np.ndarray]:
        """``T_reference_from_camera`` of every camera, as (4, 4) arrays."""
        return {camera.serial: camera.matrix for camera in self.cameras}

    def frame_transforms(self, frame: str) -> dict[str, np.ndarray]:
        """Every camera's pose (4, 4) in ``frame``: "reference" (``T_reference_from_camera``) or
        "booth" (``T_booth_from_camera``); ``CalibrationError`` when the document has no booth frame."""
        if frame == REFERENCE_FRAME:
            return self.transforms()
        if frame != BOOTH_FRAME:
            raise CalibrationError(f"unknown frame {frame!r} (available: {', '.join(FRAMES)})")
        if self.booth_frame is None:
            raise CalibrationError("the document has no booth_frame; calibrate with --frame booth to add one")
        booth_from_reference = self.booth_frame.matrix
        return {serial: booth_from_reference @ matrix for serial, matrix in self.transforms().items()}


def utc_now_iso() -> str:
    """The current time as the document's ``created_at`` (UTC, seconds, trailing Z)."""
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def load_extrinsics(path: Path) -> ExtrinsicsDocument:
    """Read and validate an extrinsics document; errors name the file and the field."""
    try:
        return ExtrinsicsDocument.model_validate_json(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise CalibrationError(f"{path}: not found") from error
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise CalibrationError(f"{path}: {where}: {first['msg']}") from error


def dump_extrinsics(document: ExtrinsicsDocument) -> str:
    """The document as JSON text (indented, stable key order)."""
    return json.dumps(document.model_dump(mode="json"), indent=2) + "\n"


def to_calibmarker(document: ExtrinsicsDocument, transforms: Mapping[str, np.ndarray] | None = None) -> str:
    """The paper's ``calibrationFile.cfg``: ``idCam:k=serial`` and ``matCam:k=`` 16 row-major values.

    Cameras are numbered from 0 in the document's order (top row first, pillar by pillar);
    ``transforms`` (serial -> (4, 4), e.g. ``frame_transforms("booth")``) replace the document's
    ``T_reference_from_camera``.
    """
    poses = document.transforms() if transforms is None else transforms
    lines = [f"numCams={len(document.cameras)}"]
    for index, camera in enumerate(document.cameras):
        values = ",".join(f"{value:.9g}" for value in np.asarray(poses[camera.serial]).ravel())
        lines += [f"idCam:{index}={camera.serial}", f"matCam:{index}={values}"]
    return "\n".join(lines) + "\n"


def _group_dict(group: GroupMetrics) -> dict[str, Any]:
    return {
        "cameras": list(group.serials),
        "positions": group.positions,
        "position_error_mm": group.position_error_mm,
        "angle_error_deg": group.angle_error_deg,
        "edge_error_mm": group.edge_error_mm,
        "plane_angle_error_deg": group.plane_angle_error_deg,
    }


def metrics_dict(table: Table1) -> dict[str, Any]:
    """The paper's Table 1 as the document's ``metrics`` (``per_row``, ``inter_row``, ``total``)."""
    return {
        "per_row": {group.name: _group_dict(group) for group in table.rows},
        "inter_row": {group.name: _group_dict(group) for group in table.row_pairs},
        "total": _group_dict(table.total),
    }


def _sensor_keys(sensors: SensorCalibration | None) -> dict[str, Any]:
    if sensors is None:
        return {}
    color = sensors.color_intrinsics
    return {"depth_intrinsics": IntrinsicsEntry.of(sensors.depth_intrinsics),
            "color_intrinsics": None if color is None else IntrinsicsEntry.of(color),
            "T_color_from_depth": None if color is None else np.asarray(sensors.color_from_depth).tolist(),
            "depth_units_m": sensors.depth_units_m}


def document_from_result(result: CalibrationResult, source: dict[str, Any], version: int = 0,
                         created_at: str | None = None, booth_frame: BoothFrame | None = None,
                         sensors: Mapping[str, SensorCalibration] | None = None) -> ExtrinsicsDocument:
    """The extrinsics document of a calibration; uncalibrated cameras are listed with their reasons.

    ``booth_frame`` (optional) adds the document's ``booth_frame`` and every camera's
    ``T_booth_from_camera``; ``sensors`` (per serial, from the recordings the calibration used)
    add each camera's intrinsics, depth-to-colour extrinsic and depth units.
    """
    sensors = sensors or {}
    cameras = [
        CameraExtrinsics(
            serial=camera.serial, row=camera.row, col=camera.col,
            T_reference_from_camera=np.asarray(camera.T_reference_from_camera).tolist(),
            depth_scale=camera.total_depth_scale, residual_mm=camera.residual_mm, residual_deg=camera.residual_deg,
            observations=camera.observations,
            depth_correction=camera.depth_correction.to_dict() if camera.depth_correction is not None else None,
            uncertainty_deg=camera.uncertainty_deg, uncertainty_mm=camera.uncertainty_mm,
            heldout_mm=camera.heldout_mm, heldout_deg=camera.heldout_deg,
            predicted_mm=camera.predicted_mm, predicted_deg=camera.predicted_deg,
            verdict=camera.verdict, verdict_reason=camera.verdict_reason,
            T_booth_from_camera=None if booth_frame is None
            else booth_frame.in_booth(camera.T_reference_from_camera).tolist(),
            **_sensor_keys(sensors.get(camera.serial)),
        )
        for camera in result.cameras
    ]
    return ExtrinsicsDocument(
        version=version,
        created_at=created_at or utc_now_iso(),
        reference_camera=result.reference_camera,
        method=result.method,
        cameras=cameras,
        metrics=metrics_dict(result.metrics),
        source=source,
        uncalibrated=[
            {"serial": c.serial, "row": c.row, "col": c.col, "reason": c.reason} for c in result.uncalibrated
        ],
        booth_frame=None if booth_frame is None else BoothFrameEntry.model_validate(booth_frame.to_dict()),
    )

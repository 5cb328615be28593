"""Feature-extraction results kept beside a session's recordings, so a calibration need not repeat them.

A capture runs the calibration's feature extraction on every camera's burst anyway (its summary
says whether the cube was seen with three faces), so it keeps the result beside the recording::

    <session>/h<NN>-c<K>/<serial>.bag              the recording
    <session>/h<NN>-c<K>/<serial>.features.npz     what feature extraction made of it

A calibration uses the kept result only when it was made from exactly this recording (its SHA-256)
with exactly the same settings (feature parameters, cube edge, depth-scale factor) by the same
feature-extraction code (the SHA-256 of its modules); anything else, or a file that cannot be read,
is a miss and the recording is read again. The file holds numbers only (``numpy.load`` with
``allow_pickle=False``) and is written to a temp file and renamed, so a torn write reads as a miss.
Recording-set readers skip it (only ``.bag`` and ``.db3`` are recordings).

The seed of the extraction's random choices comes from the recording's digest, so the same
recording gives the same observation whichever set it is in and whoever extracted it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera_model import Distortion, Intrinsics
from calibration.errors import CalibrationError
from calibration.features import FeatureParams, ObservationDiagnostics, observe_cube_with_diagnostics
from calibration.observation import CubeObservation, FacePlane, RejectedObservation
from calibration.rgbd import RGBDFrame
from calibration.scene_planes import ScenePlane
from cameras.recording import Recording, SensorCalibration

CACHE_SUFFIX = ".features.npz"
# bump when the file's layout changes (2: the recording's colour intrinsics, extrinsic, depth units;
# 3: one to three faces, the edge-centre sigma)
FORMAT = 3
# The modules whose code decides what feature extraction produces: a change in any invalidates caches.
EXTRACTION_MODULES = (
    "calibration.camera_model", "calibration.cube_fit", "calibration.faces", "calibration.features",
    "calibration.observation", "calibration.point_cloud", "calibration.rgbd", "calibration.scene_planes",
    "calibration.segmentation",
)
SEED_HEX_DIGITS = 16  # 64 bits of the digest seed the extraction

Observation = CubeObservation | RejectedObservation


@dataclass(frozen=True, slots=True)
class ExtractionKey:
    """What an extraction result depends on: the recording's SHA-256 (hex), the settings, the code."""

    recording_sha256: str
    params: FeatureParams
    edge_m: float
    depth_scale_factor: float

    @property
    def seed(self) -> int:
        """The seed of the extraction's random choices (from the recording's digest)."""
        return int(self.recording_sha256[:SEED_HEX_DIGITS], 16)

    def fingerprint(self) -> str:
        """One string that differs whenever anything the result depends on differs."""
        parts = [str(FORMAT), extraction_code_sha256(), self.recording_sha256, repr(self.params),
                 repr(float(self.edge_m)), repr(float(self.depth_scale_factor))]
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()


@dataclass(frozen=True, slots=True, eq=False)
class CachedExtraction:
    """A kept extraction result: the observation (its ``position`` as the caller names it), the
    recording's depth intrinsics, and the stage times (s) the extraction took when it was made;
    ``sensors``: all the recording said about its sensors (the extrinsics document carries them)."""

    result: Observation
    depth_intrinsics: Intrinsics | None
    timings_s: dict[str, float]
    sensors: SensorCalibration | None = None


def observe(frames: Sequence[RGBDFrame], position: str, key: ExtractionKey,
            clock: Callable[[], float] | None = None) -> ObservationDiagnostics:
    """Feature extraction of one camera's burst under ``key`` (its settings and seed)."""
    return observe_cube_with_diagnostics(frames, position, key.edge_m, key.depth_scale_factor, key.params, key.seed,
                                         clock=clock)


@cache
def extraction_code_sha256() -> str:
    """SHA-256 (hex) of the feature-extraction modules' source."""
    digest = hashlib.sha256()
    for name in EXTRACTION_MODULES:
        digest.update(Path(importlib.import_module(name).__file__ or "").read_bytes())
    return digest.hexdigest()


def recording_sha256(path: Path) -> str:
    """SHA-256 (hex) of a recording file's bytes."""
    with open(path, "rb") as stream:
        return hashlib.file_digest(stream, "sha256").hexdigest()


def cache_path(recording: Path) -> Path:
    """Where the extraction result of ``recording`` (``<serial>.bag``) is kept."""
    return recording.with_name(recording.stem + CACHE_SUFFIX)


def save_extraction(recording: Path, key: ExtractionKey, extraction: CachedExtraction) -> Path:
    """Keep ``extraction`` beside ``recording`` (temp file, then rename); returns the file."""
    path = cache_path(recording)
    arrays, meta = _encode(extraction.result)
    meta.update(key=key.fingerprint(), timings_s=extraction.timings_s,
                intrinsics=_intrinsics_dict(extraction.depth_intrinsics), sensors=_sensors_dict(extraction.sensors))
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temp, "wb") as stream:
            np.savez(stream, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return path


def load_extraction(recording: Path, key: ExtractionKey, position: str) -> CachedExtraction | None:
    """The kept extraction result of ``recording`` if it was made under ``key``, named for
    ``position``; None when there is none, it was made otherwise, or it cannot be read."""
    path = cache_path(recording)
    try:
        with open(path, "rb") as stream, np.load(stream, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in stored.files}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("key") != key.fingerprint():
            return None
        result = _decode(meta, arrays, position)
        timings = {str(name): float(value) for name, value in meta["timings_s"].items()}
        depth = _intrinsics(meta["intrinsics"])
        return CachedExtraction(result, depth, timings, _sensors(meta["sensors"], depth))
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError, CalibrationError,
            zipfile.BadZipFile):
        return None  # no file, a torn or foreign one: the recording is read again


def _encode(result: Observation) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    meta: dict[str, Any] = {"serial": result.serial}
    if isinstance(result, RejectedObservation):
        meta["rejected"] = result.reason
        return {}, meta
    arrays = {"camera_from_cube": result.camera_from_cube}
    for index, face in enumerate(result.faces):
        arrays |= {f"face{index}_normal": face.normal, f"face{index}_centroid": face.centroid,
                   f"face{index}_points": face.points}
    for index, plane in enumerate(result.scene_planes):
        arrays |= {f"plane{index}_normal": plane.normal, f"plane{index}_points": plane.points,
                   f"plane{index}_pixels": plane.pixels}
    meta |= {"edge_m": result.edge_m, "rms_m": result.rms_m, "quality": result.quality,
             "edge_centre_sigma_m": result.edge_centre_sigma_m,
             "face_rms_m": [face.rms_m for face in result.faces],
             "planes": [{"offset_m": p.offset_m, "rms_m": p.rms_m, "inliers": p.inliers} for p in result.scene_planes]}
    return arrays, meta


def _decode(meta: dict[str, Any], arrays: dict[str, np.ndarray], position: str) -> Observation:
    serial = str(meta["serial"])
    if "rejected" in meta:
        return RejectedObservation(serial, position, str(meta["rejected"]))
    faces = tuple(
        FacePlane(_array(arrays, f"face{i}_normal", (3,)), _array(arrays, f"face{i}_centroid", (3,)),
                  _array(arrays, f"face{i}_points", (-1, 3)), float(meta["face_rms_m"][i]))
        for i in range(len(meta["face_rms_m"]))
    )
    planes = tuple(
        ScenePlane(_array(arrays, f"plane{i}_normal", (3,)), float(plane["offset_m"]),
                   _array(arrays, f"plane{i}_points", (-1, 3)), _array(arrays, f"plane{i}_pixels", (-1, 2)),
                   float(plane["rms_m"]), int(plane["inliers"]))
        for i, plane in enumerate(meta["planes"])
    )
    return CubeObservation(serial, position, _array(arrays, "camera_from_cube", (4, 4)), faces,
                           float(meta["edge_m"]), float(meta["rms_m"]), float(meta["quality"]), planes,
                           float(meta["edge_centre_sigma_m"]))


def _array(arrays: dict[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray:
    array = arrays[name]
    if array.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, array.shape, strict=True)):
        raise ValueError(f"{name}: shape {array.shape}, expected {shape}")
    return array


def _intrinsics_dict(intrinsics: Intrinsics | None) -> dict[str, Any] | None:
    if intrinsics is None:
        return None
    values = dataclasses.asdict(intrinsics)
    values["model"] = str(intrinsics.model)
    return values


def _intrinsics(values: dict[str, Any] | None) -> Intrinsics | None:
    if values is None:
        return None
    return Intrinsics(int(values["width"]), int(values["height"]), float(values["fx"]), float(values["fy"]),
                      float(values["ppx"]), float(values["ppy"]), Distortion(values["model"]),
                      tuple(float(c) for c in values["coeffs"]))  # type: ignore[arg-type]


def _sensors_dict(sensors: SensorCalibration | None) -> dict[str, Any] | None:
    if sensors is None:
        return None
    return {"color_intrinsics": _intrinsics_dict(sensors.color_intrinsics),
            "color_from_depth": np.asarray(sensors.color_from_depth, dtype=np.float64).tolist(),
            "depth_units_m": float(sensors.depth_units_m)}


def _sensors(values: dict[str, Any] | None, depth: Intrinsics | None) -> SensorCalibration | None:
    if values is None or depth is None:
        return None
    color_from_depth = np.asarray(values["color_from_depth"], dtype=np.float64)
    if color_from_depth.shape != (4, 4):
        raise ValueError(f"color_from_depth: shape {color_from_depth.shape}, expected (4, 4)")
    return SensorCalibration(depth, _intrinsics(values["color_intrinsics"]), color_from_depth,
                             float(values["depth_units_m"]))


def extract_and_keep(recording: Recording, path: Path, params: FeatureParams, edge_m: float,
                     depth_scale_factor: float) -> ObservationDiagnostics:
    """Feature extraction of the burst just written to ``path``, kept beside it for the calibration."""
    key = ExtractionKey(recording_sha256(path), params, edge_m, depth_scale_factor)
    diagnostics = observe(recording.frames(), path.parent.name, key, clock=time.perf_counter)
    save_extraction(path, key, CachedExtraction(diagnostics.result, recording.depth_intrinsics, diagnostics.timings_s,
                                                recording.sensors))
    return diagnostics

"""Exports derived from an extrinsics document, in the reference camera's frame or, when the document
carries one, the floor-aligned booth frame: the merged cube cloud (PLY), and what reconstruction
software reads without our code (Open3D camera parameters and trajectories, and per camera a
depth-correction map: one factor per depth pixel)."""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import uuid
import zipfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.transforms import apply_transform, invert_transform
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument

OPEN3D_MANIFEST = "cameras.json"
DEPTH_TRAJECTORY, COLOR_TRAJECTORY = "depth_trajectory.json", "color_trajectory.json"
MAP_SUFFIX = ".depth_correction.npy"
PALETTE = np.array(  # one colour per camera in merged clouds (tab20-like), cycled
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
     [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207], [174, 199, 232], [255, 187, 120]],
    dtype=np.float64,
) / 255


def transforms_in_frame(document: ExtrinsicsDocument, frame: str, path: Path) -> dict[str, np.ndarray]:
    """Every camera's pose (4, 4) in ``frame`` ("reference" or "booth") for an export of the document
    read from ``path``; ``CalibrationError`` naming the file when it has no booth frame."""
    try:
        return document.frame_transforms(frame)
    except CalibrationError as error:
        raise CalibrationError(f"{path}: {error}") from error


def merged_cube_cloud(observations: Iterable[CubeObservation], transforms: Mapping[str, np.ndarray],
                      order: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Every observation's cube face points mapped into the reference frame.

    Returns points (N, 3) metres and the index (N,) into ``order`` of the camera each came from;
    cameras without a transform are left out.
    """
    chunks, owners = [], []
    for observation in observations:
        if observation.serial in transforms:
            points = apply_transform(transforms[observation.serial], observation.points)
            chunks.append(points)
            owners.append(np.full(len(points), order.index(observation.serial)))
    if not chunks:
        return np.empty((0, 3)), np.empty(0, dtype=int)
    return np.concatenate(chunks), np.concatenate(owners)


def write_atomically(path: Path, write: Callable[[Path], bool]) -> None:
    """Let ``write`` (a library writer that returns False on failure) write a temp file beside
    ``path``, then rename it into place: a reader sees the old file or the new, never half."""
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(descriptor)
    try:
        if not write(Path(temporary)):
            raise OSError(f"{path}: could not be written")
        os.replace(temporary, path)
    finally:
        Path(temporary).unlink(missing_ok=True)


def write_ply(path: Path, points: np.ndarray, owners: np.ndarray) -> None:
    """Write a coloured point cloud (colour = camera) as binary PLY, atomically."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(PALETTE[owners % len(PALETTE)])
    write_atomically(path, lambda temporary: o3d.io.write_point_cloud(str(temporary), cloud, write_ascii=False))


def write_text_atomically(path: Path, text: str) -> None:
    """Write-temp, fsync, rename, fsync the folder: a reader sees the old file or the new, never half."""
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    finally:
        Path(temporary).unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# Depth-correction maps


def depth_correction_map(camera: CameraExtrinsics, depth: Intrinsics) -> np.ndarray:
    """The camera's depth correction as one factor per depth pixel, (height, width) float32:
    true depth (m) = recorded z16 value x depth units (m) x factor.

    The factor is the document's ``depth_scale`` (booth.toml's fixed factor times the estimated
    scale) times ``1 + field(u, v)``, evaluated exactly as ``calibration.depth_model`` applies it
    (``u = column / (width - 1)``, ``v = row / (height - 1)``). ``CalibrationError`` naming the
    camera when the field was estimated on another image size than ``depth``'s.
    """
    correction = None if camera.depth_correction is None else DepthCorrection.from_dict(camera.depth_correction)
    if correction is None or not correction.has_field:
        return np.full((depth.height, depth.width), camera.depth_scale, dtype=np.float32)
    if (correction.width, correction.height) != (depth.width, depth.height):
        raise CalibrationError(f"camera {camera.serial}: its depth field was estimated on {correction.width}x"
                               f"{correction.height} depth images, not {depth.width}x{depth.height}")
    columns, rows = depth.pixel_grid()
    uv = np.column_stack([columns.ravel() / (depth.width - 1), rows.ravel() / (depth.height - 1)])
    # depth_scale = booth.toml's factor x correction.scale, and factors() = correction.scale x (1 + field)
    factors = camera.depth_scale * correction.factors(uv) / correction.scale
    return factors.reshape(depth.height, depth.width).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Open3D


def _pinhole(intrinsics: Intrinsics, camera_from_world: np.ndarray) -> o3d.camera.PinholeCameraParameters:
    parameters = o3d.camera.PinholeCameraParameters()
    parameters.intrinsic = o3d.camera.PinholeCameraIntrinsic(intrinsics.width, intrinsics.height, intrinsics.fx,
                                                             intrinsics.fy, intrinsics.ppx, intrinsics.ppy)
    parameters.extrinsic = camera_from_world
    return parameters


def _write_trajectory(path: Path, parameters: list[o3d.camera.PinholeCameraParameters]) -> None:
    trajectory = o3d.camera.PinholeCameraTrajectory()
    trajectory.parameters = parameters
    if not o3d.io.write_pinhole_camera_trajectory(str(path), trajectory):
        raise OSError(f"{path}: Open3D could not write the trajectory")


def _write_open3d_files(document: ExtrinsicsDocument, poses: Mapping[str, np.ndarray], frame: str,
                        folder: Path) -> dict[str, Any]:
    manifest: dict[str, Any] = {
        "description": "Open3D PinholeCameraParameters per camera (o3d.io.read_pinhole_camera_parameters) and "
                       "trajectories of all cameras (o3d.io.read_pinhole_camera_trajectory), in document order. "
                       "Open3D's extrinsic is camera-from-world, the inverse of the document's pose. Open3D's pinhole "
                       "has no distortion: each stream's model and coefficients are listed here. Depth: true depth (m) "
                       "= recorded z16 x depth_units_m x the camera's depth_correction map at that depth pixel.",
        "world_frame": frame, "reference_camera": document.reference_camera, "version": document.version,
        "units": "metres", "depth_trajectory": DEPTH_TRAJECTORY, "color_trajectory": COLOR_TRAJECTORY, "cameras": [],
    }
    depth_parameters, color_parameters = [], []
    for camera in document.cameras:
        sensors = camera.sensors()
        if sensors is None:
            raise CalibrationError(f"camera {camera.serial}: the document has no intrinsics for it (calibrated "
                                   "before documents carried them): calibrate again to export for Open3D")
        camera_from_world = invert_transform(poses[camera.serial])
        depth = _pinhole(sensors.depth_intrinsics, camera_from_world)
        if not o3d.io.write_pinhole_camera_parameters(str(folder / f"{camera.serial}.depth.json"), depth):
            raise OSError(f"{folder}: Open3D could not write {camera.serial}.depth.json")
        np.save(folder / f"{camera.serial}{MAP_SUFFIX}", depth_correction_map(camera, sensors.depth_intrinsics))
        depth_parameters.append(depth)
        entry: dict[str, Any] = {
            "serial": camera.serial, "row": camera.row, "col": camera.col,
            "depth": f"{camera.serial}.depth.json", "depth_correction": f"{camera.serial}{MAP_SUFFIX}",
            "depth_units_m": sensors.depth_units_m, "depth_scale": camera.depth_scale,
            "depth_distortion": {"model": str(sensors.depth_intrinsics.model),
                                 "coeffs": list(sensors.depth_intrinsics.coeffs)},
        }
        if sensors.color_intrinsics is not None:
            color = _pinhole(sensors.color_intrinsics, sensors.color_from_depth @ camera_from_world)
            if not o3d.io.write_pinhole_camera_parameters(str(folder / f"{camera.serial}.color.json"), color):
                raise OSError(f"{folder}: Open3D could not write {camera.serial}.color.json")
            color_parameters.append(color)
            entry |= {"color": f"{camera.serial}.color.json",
                      "color_distortion": {"model": str(sensors.color_intrinsics.model),
                                           "coeffs": list(sensors.color_intrinsics.coeffs)},
                      "T_color_from_depth": np.asarray(sensors.color_from_depth).tolist()}
        manifest["cameras"].append(entry)
    _write_trajectory(folder / DEPTH_TRAJECTORY, depth_parameters)
    if color_parameters:
        _write_trajectory(folder / COLOR_TRAJECTORY, color_parameters)
    else:
        manifest.pop("color_trajectory")
    (folder / OPEN3D_MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest


def write_open3d_export(document: ExtrinsicsDocument, poses: Mapping[str, np.ndarray], frame: str, out: Path,
                        force: bool = False) -> dict[str, Any]:
    """Write the Open3D export of ``document`` into the folder ``out``; returns its manifest.

    ``poses``: every camera's pose (4, 4) in the export's world ``frame`` ("reference" or "booth").
    Files: ``<serial>.depth.json`` / ``<serial>.color.json`` (PinholeCameraParameters of each
    stream, extrinsic = camera-from-world), ``depth_trajectory.json`` / ``color_trajectory.json``
    (PinholeCameraTrajectory, document order), ``<serial>.depth_correction.npy`` (see
    ``depth_correction_map``) and ``cameras.json`` (which file is which, distortion, depth units).
    Written in a hidden folder beside ``out`` and renamed into place: ``out`` is whole or absent.
    An existing non-empty ``out`` is refused (``CalibrationError``) unless ``force``.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise CalibrationError(f"{out}: already exists; pass --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}-{uuid.uuid4().hex[:8]}.partial")
    staging.mkdir()
    try:
        manifest = _write_open3d_files(document, poses, frame, staging)
        old = out.with_name(f".{out.name}-{uuid.uuid4().hex[:8]}.old")
        if out.exists():
            out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return manifest


def open3d_zip(document: ExtrinsicsDocument, poses: Mapping[str, np.ndarray], frame: str, name: str) -> bytes:
    """The Open3D export (``write_open3d_export``) as a zip archive whose files lie in folder ``name``."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch) / name
        write_open3d_export(document, poses, frame, folder)
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(folder.iterdir()):
                archive.write(path, f"{name}/{path.name}")
    return buffer.getvalue()


def ply_bytes(points: np.ndarray, colors: np.ndarray) -> bytes:
    """A coloured point cloud as binary little-endian PLY, in memory (a scan of the booth is private:
    it is sent, never written to disk): ``points`` (N, 3) metres as float32, ``colors`` (N, 3) 0-1."""
    vertices = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                            ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertices[name] = np.clip(np.rint(colors[:, channel] * 255), 0, 255)
    header = ("ply\nformat binary_little_endian 1.0\ncomment booth calibration scan, metres\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return header.encode("ascii") + vertices.tobytes()

"""Exports derived from an extrinsics document: the merged cube cloud (PLY) and cloud comparisons,
in the reference camera's frame or, when the document carries one, the floor-aligned booth frame."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import open3d as o3d

from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.transforms import apply_transform
from service.extrinsics_document import ExtrinsicsDocument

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


def write_ply(path: Path, points: np.ndarray, owners: np.ndarray) -> None:
    """Write a coloured point cloud (colour = camera) as binary PLY, atomically."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(PALETTE[owners % len(PALETTE)])
    path = Path(path)
    descriptor, temporary = tempfile.mkstemp(suffix=".ply", dir=path.parent)
    os.close(descriptor)
    try:
        if not o3d.io.write_point_cloud(temporary, cloud, write_ascii=False):
            raise OSError(f"{path}: Open3D could not write the point cloud")
        os.replace(temporary, path)
    finally:
        Path(temporary).unlink(missing_ok=True)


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

"""The virtual booth's known scene (cube, tripod, floor, walls, pillars, housings) as Open3D meshes,
for measuring how far points land from the surfaces that were really there."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from calibration.transforms import apply_transform
from cameras.virtual_booth.layout import Box, Cylinder, VirtualBooth

CYLINDER_SEGMENTS = 96  # a 16 mm column's facets lie within 0.01 mm of the true surface


def _box_mesh(box: Box) -> o3d.geometry.TriangleMesh:
    size = 2 * np.asarray(box.half_extents_m)
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-size / 2)
    return mesh.transform(box.world_from_box)


def _cylinder_mesh(cylinder: Cylinder) -> o3d.geometry.TriangleMesh:
    axis = np.asarray(cylinder.end_m) - np.asarray(cylinder.start_m)
    length = float(np.linalg.norm(axis))
    mesh = o3d.geometry.TriangleMesh.create_cylinder(cylinder.radius_m, length, resolution=CYLINDER_SEGMENTS)
    direction = axis / length
    rotation = o3d.geometry.get_rotation_matrix_from_axis_angle(
        np.cross([0.0, 0.0, 1.0], direction) / max(np.linalg.norm(np.cross([0.0, 0.0, 1.0], direction)), 1e-12)
        * np.arccos(np.clip(direction[2], -1.0, 1.0)))
    mesh.rotate(rotation, center=(0, 0, 0))
    return mesh.translate((np.asarray(cylinder.start_m) + np.asarray(cylinder.end_m)) / 2)


class SceneTruth:
    """Distances (metres) from points in the reference camera's frame to the true scene at one position."""

    def __init__(self, booth: VirtualBooth, position: str) -> None:
        self.reference_from_world = np.linalg.inv(booth.camera(booth.reference_serial).world_from_depth)
        self.scene = o3d.t.geometry.RaycastingScene()
        for primitive in booth.scene(position):
            mesh = _box_mesh(primitive) if isinstance(primitive, Box) else _cylinder_mesh(primitive)
            mesh.transform(self.reference_from_world)
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def distances(self, points_reference: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) of each point (N, 3) to the nearest true surface."""
        query = o3d.core.Tensor(np.asarray(points_reference, dtype=np.float32))
        return self.scene.compute_distance(query).numpy().astype(np.float64)

    def in_world(self, points_reference: np.ndarray) -> np.ndarray:
        return apply_transform(np.linalg.inv(self.reference_from_world), points_reference)


def signed_distances(truth: SceneTruth, points_reference: np.ndarray, camera_reference: np.ndarray) -> np.ndarray:
    """Distance (N,) of each point to its nearest true surface, positive on the camera's side of it."""
    query = o3d.core.Tensor(np.asarray(points_reference, dtype=np.float32))
    closest = truth.scene.compute_closest_points(query)
    nearest = closest["points"].numpy().astype(np.float64)
    normals = closest["primitive_normals"].numpy().astype(np.float64)
    normals *= np.sign(np.einsum("ij,ij->i", normals, camera_reference - nearest))[:, None]
    return np.einsum("ij,ij->i", points_reference - nearest, normals)


def landing_error_m(points: np.ndarray, signed: np.ndarray, patch_m: float, min_points: int) -> float:
    """RMS over patches (cubes of ``patch_m``) holding at least ``min_points`` points of the mean
    signed distance there: where the surface lands once stereo noise, independent per point, is
    averaged out."""
    keys = np.floor(points / patch_m).astype(np.int64)
    _, patch, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    patch = patch.ravel()
    means = np.bincount(patch, weights=signed) / counts
    kept = counts >= min_points
    return float(np.sqrt(np.average(means[kept] ** 2, weights=counts[kept])))

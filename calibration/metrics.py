"""The paper's quality metrics (section 4, Tables 1 and 3) and errors against exact ground truth.

Table 1 reconstructs the cube with the calibration: every camera's cube at each position is mapped
into the reference frame (in one face labelling per position, see ``calibration.cube_symmetry``)
and the cameras of a group (one row, two adjacent rows together, all) are compared: the mean
face-centre distance and normal angle between every two of them, and the shape of the cube merged
from their face points (edge length against the known edge, angles between adjacent planes).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist, directed_hausdorff
from scipy.spatial.transform import Rotation

from calibration.cube_symmetry import (
    cube_rotations,
    model_faces,
    resolve_observation_symmetries,
    visible_face_indices,
)
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.procrustes import vector_angles
from calibration.transforms import apply_transform, invert_transform

if TYPE_CHECKING:
    from calibration.result import CalibrationResult

M_TO_MM = 1000.0
MIN_FACE_POINTS = 10  # fewer merged points than this do not define a plane for the shape metrics
DEFAULT_WASSERSTEIN_POINTS = 2000  # exact assignment is O(n^3); 2000 points take well under a second
WASSERSTEIN_SEED = 0  # subsampling is seeded so the metric is repeatable


@dataclass(frozen=True, slots=True, eq=False)
class PositionReconstruction:
    """One position's cubes from several cameras, mapped into the reference frame.

    ``serials`` (n,) and ``observations`` in camera order; ``symmetries`` (n,) int indices into
    ``cube_rotations()``; ``reference_from_camera`` (n, 4, 4) the calibration;
    ``reference_from_cube`` (n, 4, 4) each camera's cube pose in the common labelling;
    ``face_centres``, ``face_normals`` (n, 6, 3) the model faces (+x, -x, +y, -y, +z, -z) in the
    reference frame, metres.
    """

    position: str
    serials: tuple[str, ...]
    observations: tuple[CubeObservation, ...]
    symmetries: np.ndarray
    reference_from_camera: np.ndarray
    reference_from_cube: np.ndarray
    face_centres: np.ndarray
    face_normals: np.ndarray

    def select(self, members: np.ndarray) -> PositionReconstruction:
        """The same position with only the cameras where ``members`` (n,) bool is true."""
        return PositionReconstruction(
            position=self.position,
            serials=tuple(s for s, keep in zip(self.serials, members, strict=True) if keep),
            observations=tuple(o for o, keep in zip(self.observations, members, strict=True) if keep),
            symmetries=self.symmetries[members],
            reference_from_camera=self.reference_from_camera[members],
            reference_from_cube=self.reference_from_cube[members],
            face_centres=self.face_centres[members],
            face_normals=self.face_normals[members],
        )

    def pairwise(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean face-centre distance (n, n) in metres and mean normal angle (n, n) in radians."""
        distances = np.linalg.norm(self.face_centres[:, None] - self.face_centres[None], axis=-1).mean(axis=-1)
        angles = vector_angles(self.face_normals[:, None], self.face_normals[None]).mean(axis=-1)
        return distances, angles


def camera_residuals(
    serial: str, reconstructions: Sequence[PositionReconstruction]
) -> tuple[float | None, float | None]:
    """A camera's residual: its mean face-centre distance (mm) and normal angle (deg) to the other
    cameras at the positions they share; None where it shares none."""
    distances, angles = [], []
    for reconstruction in reconstructions:
        if serial not in reconstruction.serials or len(reconstruction.serials) < 2:
            continue
        i = reconstruction.serials.index(serial)
        pair_distances, pair_angles = reconstruction.pairwise()
        others = np.arange(len(reconstruction.serials)) != i
        distances.append(pair_distances[i, others].mean())
        angles.append(pair_angles[i, others].mean())
    if not distances:
        return None, None
    return float(np.mean(distances) * M_TO_MM), float(np.degrees(np.mean(angles)))


def reconstruct_positions(
    observations: Iterable[CubeObservation],
    reference_from_camera: Mapping[str, np.ndarray],
    camera_order: Sequence[str],
) -> list[PositionReconstruction]:
    """Every position's observations (of cameras with a transform) in the reference frame, sorted by position.

    ``reference_from_camera`` maps serial to ``T_reference_from_camera`` (4, 4); ``camera_order``
    fixes the order within a position and the labelling anchor (see
    ``cube_symmetry.resolve_observation_symmetries``).
    """
    rank = {serial: i for i, serial in enumerate(camera_order)}
    usable = [o for o in observations if o.serial in reference_from_camera and o.serial in rank]
    symmetries = resolve_observation_symmetries(usable, reference_from_camera, camera_order)
    by_position: dict[str, list[CubeObservation]] = {}
    for observation in usable:
        by_position.setdefault(observation.position, []).append(observation)
    reconstructions = []
    for position in sorted(by_position):
        group = sorted(by_position[position], key=lambda o: rank[o.serial])
        indices = np.array([symmetries[(o.serial, position)] for o in group])
        symmetry = np.tile(np.eye(4), (len(group), 1, 1))
        symmetry[:, :3, :3] = cube_rotations()[indices]
        calibrations = np.array([reference_from_camera[o.serial] for o in group])
        poses = calibrations @ np.array([o.camera_from_cube for o in group]) @ symmetry
        centres, normals = model_faces(poses, np.array([o.edge_m for o in group]))
        reconstructions.append(
            PositionReconstruction(
                position=position,
                serials=tuple(o.serial for o in group),
                observations=tuple(group),
                symmetries=indices,
                reference_from_camera=calibrations,
                reference_from_cube=poses,
                face_centres=centres,
                face_normals=normals,
            )
        )
    return reconstructions


@dataclass(frozen=True, slots=True)
class GroupMetrics:
    """Table 1 cell for one group of cameras (a row, two adjacent rows, or all).

    ``position_error_mm`` / ``angle_error_deg``: mean over every pair of the group's cameras at every
    position of the mean face-centre distance / normal angle between their reconstructed cubes.
    ``edge_error_mm``: mean |edge - known edge| of the cube merged from the group's face points
    (opposite faces seen by the group); ``plane_angle_error_deg``: mean |angle - 90 deg| between
    its adjacent planes. None where the group has nothing to compare.
    """

    name: str
    serials: tuple[str, ...]
    positions: int
    pairs: int
    position_error_mm: float | None
    angle_error_deg: float | None
    edge_error_mm: float | None
    plane_angle_error_deg: float | None


@dataclass(frozen=True, slots=True)
class Table1:
    """The paper's Table 1 for one calibration: per row, per adjacent row pair, and total."""

    rows: tuple[GroupMetrics, ...]
    row_pairs: tuple[GroupMetrics, ...]
    total: GroupMetrics


def _mean_or_none(values: list[np.ndarray], scale: float) -> float | None:
    merged = np.concatenate(values) if values else np.empty(0)
    return float(merged.mean() * scale) if merged.size else None


def _merged_planes(reconstruction: PositionReconstruction, members: np.ndarray) -> dict[int, tuple[np.ndarray, ...]]:
    """Plane (centroid, unit normal) per common-labelling face index from the members' face points."""
    points: dict[int, list[np.ndarray]] = {}
    for i in np.flatnonzero(members):
        observation = reconstruction.observations[i]
        reference_from_cam = reconstruction.reference_from_camera[i]
        faces = visible_face_indices(int(reconstruction.symmetries[i]))[: len(observation.faces)]
        for face, index in zip(observation.faces, faces, strict=True):
            points.setdefault(int(index), []).append(apply_transform(reference_from_cam, face.points))
    planes = {}
    for index, chunks in points.items():
        merged = np.concatenate(chunks)
        if len(merged) < MIN_FACE_POINTS:
            continue
        centroid = merged.mean(axis=0)
        normal = np.linalg.svd(merged - centroid, full_matrices=False)[2][2]
        model_normal = reconstruction.face_normals[members, index].mean(axis=0)
        planes[index] = (centroid, normal if normal @ model_normal > 0 else -normal)
    return planes


def cube_shape_errors(
    reconstruction: PositionReconstruction, members: np.ndarray, edge_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Shape of the cube merged from the members' (n,) bool face points at one position.

    Returns |edge - ``edge_m``| in metres for every axis whose two opposite faces were seen, and
    |angle - 90 deg| in radians for every pair of adjacent faces seen.
    """
    planes = _merged_planes(reconstruction, members)
    edge_errors = []
    for axis in range(3):
        if 2 * axis in planes and 2 * axis + 1 in planes:
            (c_plus, n_plus), (c_minus, n_minus) = planes[2 * axis], planes[2 * axis + 1]
            direction = (n_plus - n_minus) / np.linalg.norm(n_plus - n_minus)
            edge_errors.append(abs(float((c_plus - c_minus) @ direction) - edge_m))
    angle_errors = [
        abs(float(vector_angles(planes[a][1], planes[b][1])) - np.pi / 2)
        for a in planes
        for b in planes
        if a < b and a // 2 != b // 2
    ]
    return np.array(edge_errors), np.array(angle_errors)


def group_metrics(
    name: str,
    serials: Sequence[str],
    reconstructions: Sequence[PositionReconstruction],
    edge_m: float | None = None,
) -> GroupMetrics:
    """One Table 1 cell for the cameras ``serials`` over all positions (see :class:`GroupMetrics`).

    ``edge_m`` is the known edge; default: each observation's own ``edge_m``.
    """
    wanted = set(serials)
    distances, angles, edges, plane_angles = [], [], [], []
    positions = 0
    for reconstruction in reconstructions:
        members = np.array([serial in wanted for serial in reconstruction.serials])
        if members.sum() < 2:
            continue
        positions += 1
        pair_distances, pair_angles = reconstruction.pairwise()
        upper = np.triu(np.outer(members, members), k=1)
        distances.append(pair_distances[upper])
        angles.append(pair_angles[upper])
        known = edge_m if edge_m is not None else reconstruction.observations[int(np.argmax(members))].edge_m
        edge_errors, angle_errors = cube_shape_errors(reconstruction, members, known)
        edges.append(edge_errors)
        plane_angles.append(angle_errors)
    return GroupMetrics(
        name=name,
        serials=tuple(serials),
        positions=positions,
        pairs=int(sum(len(d) for d in distances)),
        position_error_mm=_mean_or_none(distances, M_TO_MM),
        angle_error_deg=_mean_or_none(angles, np.degrees(1.0)),
        edge_error_mm=_mean_or_none(edges, M_TO_MM),
        plane_angle_error_deg=_mean_or_none(plane_angles, np.degrees(1.0)),
    )


def table1_from_reconstructions(
    reconstructions: Sequence[PositionReconstruction], rows: Sequence[Sequence[str]], edge_m: float | None = None
) -> Table1:
    """Table 1 from already reconstructed positions (see :func:`table1_metrics`)."""
    row_metrics = tuple(group_metrics(f"Row {i}", row, reconstructions, edge_m) for i, row in enumerate(rows, start=1))
    pairs = tuple(
        group_metrics(f"Row {i + 1}-{i}", [*rows[i - 1], *rows[i]], reconstructions, edge_m)
        for i in range(1, len(rows))
    )
    everyone = [serial for row in rows for serial in row]
    return Table1(rows=row_metrics, row_pairs=pairs, total=group_metrics("Total", everyone, reconstructions, edge_m))


def table1_metrics(
    result_or_transforms: CalibrationResult | Mapping[str, np.ndarray],
    observations: Iterable[CubeObservation],
    rows: Sequence[Sequence[str]],
    edge_m: float | None = None,
) -> Table1:
    """The paper's Table 1 (mm and deg per row, per adjacent row pair "Row 2-1", and total).

    ``result_or_transforms``: a ``CalibrationResult`` (its outlier observations are left out) or a
    mapping serial -> ``T_reference_from_camera`` (4, 4). ``rows`` top row first. A row pair's
    group is both rows' cameras together, as the paper reconstructs the cube "using both rows at
    the same time". Cameras without a transform are ignored.
    """
    if isinstance(result_or_transforms, Mapping):
        transforms = dict(result_or_transforms)
        order = [serial for row in rows for serial in row]
    else:
        transforms = result_or_transforms.transforms
        excluded = {(o.serial, o.position) for o in result_or_transforms.outliers}
        observations = [o for o in observations if (o.serial, o.position) not in excluded]
        reference = result_or_transforms.reference_camera
        order = [reference, *(serial for row in rows for serial in row if serial != reference)]
    return table1_from_reconstructions(reconstruct_positions(observations, transforms, order), rows, edge_m)


def _check_cloud(points: object, name: str) -> np.ndarray:
    cloud = np.asarray(points, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise CalibrationError(f"{name}: expected a non-empty (N, 3) point cloud, got shape {cloud.shape}")
    if not np.all(np.isfinite(cloud)):
        raise CalibrationError(f"{name}: contains non-finite values")
    return cloud


def hausdorff_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Hausdorff distance in metres between point clouds ``a`` (N, 3) and ``b`` (M, 3)."""
    cloud_a, cloud_b = _check_cloud(a, "a"), _check_cloud(b, "b")
    return float(max(directed_hausdorff(cloud_a, cloud_b)[0], directed_hausdorff(cloud_b, cloud_a)[0]))


def wasserstein_distance(
    a: np.ndarray,
    b: np.ndarray,
    max_points: int = DEFAULT_WASSERSTEIN_POINTS,
    rng: np.random.Generator | None = None,
) -> float:
    """Earth mover's (Wasserstein-1) distance in metres between point clouds ``a`` (N, 3) and ``b`` (M, 3).

    Exact optimal transport between equal-size uniform subsamples: both clouds are subsampled
    without replacement to ``min(N, M, max_points)`` points (``rng``, default seeded), then matched
    one-to-one by ``linear_sum_assignment`` on Euclidean distances; the result is the mean matched
    distance. Without subsampling (both clouds the same size and at most ``max_points``) it is exact.
    """
    cloud_a, cloud_b = _check_cloud(a, "a"), _check_cloud(b, "b")
    if max_points < 1:
        raise CalibrationError(f"max_points must be >= 1, got {max_points}")
    generator = rng if rng is not None else np.random.default_rng(WASSERSTEIN_SEED)
    count = min(len(cloud_a), len(cloud_b), max_points)
    sample_a = cloud_a if len(cloud_a) == count else cloud_a[generator.choice(len(cloud_a), count, replace=False)]
    sample_b = cloud_b if len(cloud_b) == count else cloud_b[generator.choice(len(cloud_b), count, replace=False)]
    cost = cdist(sample_a, sample_b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


@dataclass(frozen=True, slots=True)
class CameraTruthError:
    """One camera's error against ground truth."""

    serial: str
    rotation_deg: float
    translation_mm: float


@dataclass(frozen=True, slots=True)
class GroundTruthErrors:
    """Per-camera errors against ground truth and their summary; ``missing``: in truth, not estimated."""

    cameras: tuple[CameraTruthError, ...]
    max_rotation_deg: float
    mean_rotation_deg: float
    max_translation_mm: float
    mean_translation_mm: float
    missing: tuple[str, ...]

    def camera(self, serial: str) -> CameraTruthError:
        """The error of camera ``serial``."""
        for error in self.cameras:
            if error.serial == serial:
                return error
        raise KeyError(serial)


def ground_truth_errors(
    transforms: Mapping[str, np.ndarray],
    truth: Mapping[str, np.ndarray],
    reference: str | None = None,
) -> GroundTruthErrors:
    """Rotation (deg) and translation (mm) error of each estimated ``T_reference_from_camera`` (4, 4).

    ``transforms`` and ``truth`` map serial -> 4x4 in the same reference frame. When ``reference``
    is given both are first re-expressed relative to that camera (so truth may be in a world frame).
    Cameras only in ``transforms`` are ignored; those only in ``truth`` are listed as ``missing``.
    """
    estimated, expected = dict(transforms), dict(truth)
    if reference is not None:
        if reference not in estimated or reference not in expected:
            raise CalibrationError(f"reference camera {reference} is missing from transforms or truth")
        estimated_base, expected_base = invert_transform(estimated[reference]), invert_transform(expected[reference])
        estimated = {serial: estimated_base @ pose for serial, pose in estimated.items()}
        expected = {serial: expected_base @ pose for serial, pose in expected.items()}
    common = [serial for serial in expected if serial in estimated]
    if not common:
        raise CalibrationError("no camera has both an estimate and a ground truth")
    errors = []
    for serial in common:
        delta = invert_transform(expected[serial]) @ np.asarray(estimated[serial], dtype=np.float64)
        errors.append(
            CameraTruthError(
                serial=serial,
                rotation_deg=float(np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude())),
                translation_mm=float(np.linalg.norm(estimated[serial][:3, 3] - expected[serial][:3, 3]) * M_TO_MM),
            )
        )
    rotations = np.array([e.rotation_deg for e in errors])
    translations = np.array([e.translation_mm for e in errors])
    return GroundTruthErrors(
        cameras=tuple(errors),
        max_rotation_deg=float(rotations.max()),
        mean_rotation_deg=float(rotations.mean()),
        max_translation_mm=float(translations.max()),
        mean_translation_mm=float(translations.mean()),
        missing=tuple(serial for serial in expected if serial not in estimated),
    )

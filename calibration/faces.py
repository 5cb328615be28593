"""Face extraction (paper, section 3.4): the cube's visible planes from points and normals.

Clustering, regression and reassignment, repeated until the assignment is stable:

1. k-means on ``[p, w * n]`` (positions in metres, normals scaled by ``normal_weight_m`` so that
   a 90 deg change of normal outweighs a face's extent); the first round is seeded from ``rng``,
   later rounds from the current faces;
2. clusters too small are dropped, and points whose normal strays from the cluster's median normal;
3. clusters whose normals are not about orthogonal are one face seen twice and are merged;
4. a PCA plane per cluster (centroid, normal);
5. every point goes to the nearest plane whose normal agrees with its own and that is close
   enough; the rest (edges, the tripod, flying pixels) belong to no face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import ClusterError, kmeans2

from calibration.errors import CalibrationError

UNASSIGNED = -1  # label of a point that belongs to no face
PLANE_MIN_POINTS = 3  # a plane through fewer points has no defined normal


@dataclass(frozen=True, slots=True)
class FaceExtractionParams:
    """Thresholds of face extraction; distances in metres, angles in degrees."""

    n_clusters: int = 3  # a camera sees at most three faces of a cube
    normal_weight_m: float = 0.5  # normals 90 deg apart differ by 0.71 m in feature space, a face spans 0.25 m
    kmeans_restarts: int = 3  # the first clustering keeps the best of this many seeded starts
    kmeans_iterations: int = 20  # Lloyd iterations per k-means run; three well-separated clusters need few
    min_cluster_fraction: float = 0.04  # a face this small is seen too obliquely to fit well
    min_cluster_points: int = 50  # absolute floor for far-away cubes
    max_normal_deviation_deg: float = 20.0  # from the cluster's median normal; edge normals are ~45 deg off
    orthogonality_tolerance_deg: float = 30.0  # normals closer than 90 - this are one face: merge
    reassign_distance_m: float = 0.012  # a few times D4xx depth noise at 1-2 m
    reassign_normal_deg: float = 25.0  # point normal vs plane normal when reassigning
    max_iterations: int = 10
    stable_change_fraction: float = 0.002  # converged once at most this fraction of labels change

    def __post_init__(self) -> None:
        if self.n_clusters < 1 or self.kmeans_restarts < 1 or self.max_iterations < 1:
            raise CalibrationError("face extraction: n_clusters, kmeans_restarts and max_iterations must be >= 1")
        if not self.normal_weight_m > 0 or not self.reassign_distance_m > 0:
            raise CalibrationError("face extraction: normal_weight_m and reassign_distance_m must be > 0")
        if not 0 < self.orthogonality_tolerance_deg < 90:
            raise CalibrationError(f"face extraction: orthogonality_tolerance_deg={self.orthogonality_tolerance_deg}")


@dataclass(frozen=True, slots=True, eq=False)
class PlaneFit:
    """A plane fitted by PCA to a group of points, in the points' frame.

    ``centroid`` (3,) metres; ``normal`` (3,) unit, oriented towards the origin (the camera);
    ``indices`` (M,) of the points in the input cloud; ``points`` (M, 3) metres; ``rms_m`` RMS
    point-to-plane distance. The plane is ``normal . x + offset_m = 0``.
    """

    centroid: np.ndarray
    normal: np.ndarray
    indices: np.ndarray
    points: np.ndarray
    rms_m: float

    @property
    def offset_m(self) -> float:
        """``d`` of the plane equation ``n . x + d = 0`` (the paper's notation), metres."""
        return float(-self.normal @ self.centroid)


@dataclass(frozen=True, slots=True, eq=False)
class FaceExtraction:
    """The faces found in one cloud: ``planes`` (largest first), ``labels`` (N,) the plane index of
    each input point or -1, the ``iterations`` run and whether the assignment became stable."""

    planes: tuple[PlaneFit, ...]
    labels: np.ndarray
    iterations: int
    converged: bool


def fit_plane(points: np.ndarray, indices: np.ndarray | None = None) -> PlaneFit:
    """Least-squares (PCA) plane through points (M, 3) in metres, normal towards the origin.

    ``indices`` (M,) records where the points came from (default ``0..M-1``).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < PLANE_MIN_POINTS:
        raise CalibrationError(f"fit plane: need points of shape (M >= {PLANE_MIN_POINTS}, 3), got {points.shape}")
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2] if vt[2] @ centroid <= 0 else -vt[2]  # the camera at the origin sees the front side
    index = np.arange(len(points)) if indices is None else np.asarray(indices)
    return PlaneFit(centroid, normal, index, points, float(singular[2] / np.sqrt(len(points))))


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _kmeans(
    features: np.ndarray, init: np.ndarray | int, params: FaceExtractionParams, rng: np.random.Generator
) -> np.ndarray:
    """k-means labels (N,); ``init`` is k (seeded k-means++ restarts, best kept) or the (k, 6) seeds."""
    if not isinstance(init, int):
        return kmeans2(features, init, iter=params.kmeans_iterations, minit="matrix", missing="raise")[1]
    best, best_cost = np.zeros(len(features), dtype=np.intp), np.inf
    for _ in range(params.kmeans_restarts):
        try:
            centres, labels = kmeans2(
                features, init, iter=params.kmeans_iterations, minit="++", missing="raise", rng=rng
            )
        except ClusterError:  # an emptied cluster: this start was bad, the others decide
            continue
        cost = float(np.sum((features - centres[labels]) ** 2))
        if cost < best_cost:
            best, best_cost = labels, cost
    return best


def _median_normal(normals: np.ndarray) -> np.ndarray:
    return _unit(np.median(normals, axis=0))


def _merge_non_orthogonal(
    normals: np.ndarray, groups: list[np.ndarray], params: FaceExtractionParams
) -> list[np.ndarray]:
    """Merge groups whose median normals are closer than 90 deg minus the tolerance, closest pair first."""
    cos_merge = np.cos(np.radians(90.0 - params.orthogonality_tolerance_deg))
    while len(groups) > 1:
        directions = np.array([_median_normal(normals[group]) for group in groups])
        cosines = directions @ directions.T
        np.fill_diagonal(cosines, -np.inf)
        i, j = np.unravel_index(np.argmax(cosines), cosines.shape)
        if cosines[i, j] < cos_merge:
            break
        merged = np.concatenate([groups[i], groups[j]])
        groups = [group for k, group in enumerate(groups) if k not in (i, j)] + [merged]
    return groups


def _min_group_size(labels: np.ndarray, params: FaceExtractionParams) -> int:
    """Fewest points a face may have: the absolute floor or a fraction of the assigned points."""
    assigned = np.count_nonzero(labels != UNASSIGNED)
    return max(params.min_cluster_points, PLANE_MIN_POINTS, int(np.ceil(params.min_cluster_fraction * assigned)))


def _clean_groups(normals: np.ndarray, labels: np.ndarray, params: FaceExtractionParams) -> list[np.ndarray]:
    """Clustering clean-up: drop small clusters, stray normals, then merge non-orthogonal clusters."""
    min_size = _min_group_size(labels, params)
    cos_deviation = np.cos(np.radians(params.max_normal_deviation_deg))
    groups = []
    for label in np.unique(labels[labels != UNASSIGNED]):
        group = np.flatnonzero(labels == label)
        if len(group) < min_size:
            continue
        group = group[normals[group] @ _median_normal(normals[group]) >= cos_deviation]
        if len(group) >= min_size:
            groups.append(group)
    return _merge_non_orthogonal(normals, groups, params)


def _reassign(
    points: np.ndarray, normals: np.ndarray, planes: list[PlaneFit], params: FaceExtractionParams
) -> np.ndarray:
    """Label (N,) of the nearest agreeing plane for every point, or -1."""
    plane_normals = np.array([plane.normal for plane in planes])
    offsets = np.array([plane.offset_m for plane in planes])
    distances = np.abs(points @ plane_normals.T + offsets)
    agrees = normals @ plane_normals.T >= np.cos(np.radians(params.reassign_normal_deg))
    distances = np.where(agrees, distances, np.inf)
    nearest = np.argmin(distances, axis=1)
    close = distances[np.arange(len(points)), nearest] <= params.reassign_distance_m
    return np.where(close, nearest, UNASSIGNED)


def _final_planes(points: np.ndarray, labels: np.ndarray, params: FaceExtractionParams) -> list[PlaneFit]:
    """PCA planes of the final assignment, too-small faces dropped, largest first."""
    min_size = _min_group_size(labels, params)
    groups = [np.flatnonzero(labels == label) for label in np.unique(labels[labels != UNASSIGNED])]
    kept = sorted((group for group in groups if len(group) >= min_size), key=len, reverse=True)
    return [fit_plane(points[group], group) for group in kept]


def _check_cloud(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise CalibrationError(
            f"face extraction: points {points.shape} and normals {normals.shape} must both be (N, 3)"
        )
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
        raise CalibrationError("face extraction: points or normals contain non-finite values")
    return points, normals


def _relabel(labels: np.ndarray, planes: list[PlaneFit]) -> np.ndarray:
    """Labels (N,) that index ``planes`` (which may have been dropped or reordered)."""
    result = np.full(len(labels), UNASSIGNED)
    for k, plane in enumerate(planes):
        result[plane.indices] = k
    return result


def extract_faces(
    points: np.ndarray,
    normals: np.ndarray,
    params: FaceExtractionParams | None = None,
    rng: np.random.Generator | None = None,
) -> FaceExtraction:
    """Find the cube's visible faces in a cloud: points (N, 3) metres, unit normals (N, 3) towards the camera.

    ``rng`` seeds the first k-means (default: seed 0, so results are reproducible). Returns the
    planes (at most ``n_clusters``, largest first) with the points assigned to each.
    """
    params = params or FaceExtractionParams()
    rng = rng if rng is not None else np.random.default_rng(0)
    points, normals = _check_cloud(points, normals)
    empty = FaceExtraction((), np.full(len(points), UNASSIGNED), 0, False)
    if len(points) < max(params.min_cluster_points, params.n_clusters, PLANE_MIN_POINTS):
        return empty
    features = np.hstack([points, params.normal_weight_m * normals])
    labels = _kmeans(features, params.n_clusters, params, rng)
    previous: np.ndarray | None = None
    converged = False
    for iteration in range(1, params.max_iterations + 1):
        groups = _clean_groups(normals, labels, params)
        if not groups:
            return FaceExtraction((), empty.labels, iteration, False)
        planes = [fit_plane(points[group], group) for group in groups]
        reassigned = _reassign(points, normals, planes, params)
        converged = previous is not None and np.mean(reassigned != previous) <= params.stable_change_fraction
        previous = reassigned
        if converged:
            break
        labels = _recluster(features, reassigned, params, rng)
    assert previous is not None
    final = _final_planes(points, previous, params)
    return FaceExtraction(tuple(final), _relabel(previous, final), iteration, converged)


def _recluster(
    features: np.ndarray, labels: np.ndarray, params: FaceExtractionParams, rng: np.random.Generator
) -> np.ndarray:
    """k-means over the assigned points, seeded from the current faces (k = their number)."""
    assigned = labels != UNASSIGNED
    present = np.unique(labels[assigned])
    if present.size == 0:
        return labels
    seeds = np.array([features[labels == label].mean(axis=0) for label in present])
    result = np.full(len(labels), UNASSIGNED)
    try:
        result[assigned] = _kmeans(features[assigned], seeds, params, rng)
    except ClusterError:  # a face emptied out: keep the reassignment as it is
        return labels
    return result

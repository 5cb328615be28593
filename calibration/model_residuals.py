"""How well a calibration explains what the cameras measured: point-to-model distances per camera,
and the merged cloud of every camera's points in the reference frame.

Each face point a calibrated camera measured (camera frame, metres, booth.toml's depth factor
already applied by feature extraction) is corrected by the camera's estimated depth model, as the
global method models it (``CameraCalibration.depth_correction``: scale and field, see
``calibration.depth_model``; the paper method has none), and mapped by its
``T_reference_from_camera`` into the reference frame. There it is compared with the solved cube
model of its position: the known cube (edge ``CalibrationResult.edge_m``) at the position's
``CalibrationResult.cube_poses`` entry. For the global method that pose is the one solved together
with the cameras; for the paper method it is the mean of its inlier cameras' own cube poses mapped
through their extrinsics (``graph_calibration``).

The distance is the point's unsigned distance to the cube's surface: for a point over a face, its
point-to-plane distance to that face; beyond a face's edge, to the edge or corner. It needs no face
labels, so it is the same under the cube's 24 symmetries and the same for both methods.

Only the observations the calibration used count: those of calibrated cameras, not listed as
outliers, at positions with a solved cube pose.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.result import CalibrationResult
from calibration.transforms import apply_transform, check_transform

DEFAULT_BINS = 30  # bars per histogram: enough to show a distribution's shape on a small chart
# The histograms' common range ends at the cameras' median 99th percentile: a minority of bad cameras
# cannot squeeze every good camera's distribution into the first bin; theirs piles up in the last.
TOP_QUANTILE = 0.99
BIN_EDGE_STEP_M = 0.0005  # that range is rounded up to a multiple of 0.5 mm
MEDIAN, P95 = 0.5, 0.95
DEFAULT_CLOUD_POINTS = 20_000  # a merged cloud's size: every camera's cube faces stay dense enough to see
DEFAULT_SEED = 0


@dataclass(frozen=True, slots=True, eq=False)
class CameraModel:
    """How one calibrated camera's measured points map into the reference frame.

    ``T_reference_from_camera`` (4, 4); ``correction`` the estimated depth correction (None: none);
    ``intrinsics`` the depth intrinsics its field refers to (None: only the correction's scale applies).
    """

    serial: str
    T_reference_from_camera: np.ndarray
    correction: DepthCorrection | None = None
    intrinsics: Intrinsics | None = None

    def to_reference(self, points_camera: np.ndarray) -> np.ndarray:
        """Measured camera-frame points (N, 3), metres, corrected and mapped into the reference frame (N, 3)."""
        points = _check_points(points_camera, f"camera {self.serial}: points")
        if self.correction is not None:
            points = self.correction.apply(points, self.intrinsics)
        return apply_transform(self.T_reference_from_camera, points)


def camera_models(
    result: CalibrationResult, intrinsics: Mapping[str, Intrinsics] | None = None
) -> dict[str, CameraModel]:
    """A ``CameraModel`` per calibrated camera of ``result``, in its (booth) order.

    ``intrinsics``: serial -> depth intrinsics (needed for the global method's depth fields).
    """
    intrinsics = intrinsics or {}
    return {
        camera.serial: CameraModel(
            camera.serial,
            check_transform(camera.T_reference_from_camera, f"camera {camera.serial}: T_reference_from_camera"),
            camera.depth_correction,
            intrinsics.get(camera.serial),
        )
        for camera in result.cameras
    }


def cube_surface_distances(points_reference: np.ndarray, reference_from_cube: np.ndarray, edge_m: float) -> np.ndarray:
    """Unsigned distances (N,), metres, of points (N, 3), metres, to the surface of a cube.

    The cube has edge ``edge_m`` and sits at ``reference_from_cube`` (4, 4; its centre and axes).
    """
    points = _check_points(points_reference, "points_reference")
    pose = check_transform(reference_from_cube, "reference_from_cube")
    if not edge_m > 0:
        raise CalibrationError(f"cube edge must be > 0, got {edge_m}")
    in_cube = (points - pose[:3, 3]) @ pose[:3, :3]  # row form of R^T (p - t)
    beyond = np.abs(in_cube) - edge_m / 2  # (N, 3): > 0 outside the slab of a face pair
    outside = np.linalg.norm(np.maximum(beyond, 0.0), axis=1)
    inside = np.minimum(beyond.max(axis=1), 0.0)  # -distance to the nearest face, for points within the cube
    return np.abs(outside + inside)


def used_observations(observations: Iterable[CubeObservation], result: CalibrationResult) -> list[CubeObservation]:
    """The observations ``result`` rests on: of its calibrated cameras, not outliers, at a solved position."""
    calibrated = {camera.serial for camera in result.cameras}
    outliers = {(o.serial, o.position) for o in result.outliers}
    solved = {pose.position for pose in result.cube_poses}
    return [
        o
        for o in observations
        if o.serial in calibrated and o.position in solved and (o.serial, o.position) not in outliers
    ]


@dataclass(frozen=True, slots=True, eq=False)
class CameraResiduals:
    """One camera's point-to-model distances.

    ``counts`` (B,) points per bin of the common edges (the last bin also holds every point beyond
    the top edge, so they sum to ``points``); ``median_m`` / ``p95_m`` the median and 95th
    percentile distance, metres; ``points`` face points over ``observations`` observations.
    """

    serial: str
    row: int
    col: int
    counts: np.ndarray
    median_m: float
    p95_m: float
    points: int
    observations: int


@dataclass(frozen=True, slots=True, eq=False)
class ResidualHistograms:
    """Point-to-model distance histograms of a calibration, one per camera with points.

    ``bin_edges_m`` (B + 1,) metres, shared by every camera: from 0 to the median over cameras of
    their 99th percentile, rounded up to ``BIN_EDGE_STEP_M``, in equal bins. ``cameras`` in the result's
    (booth) order; a calibrated camera without any used observation is left out.
    """

    bin_edges_m: np.ndarray
    cameras: tuple[CameraResiduals, ...]


def camera_distances(
    observations: Iterable[CubeObservation],
    result: CalibrationResult,
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> dict[str, list[np.ndarray]]:
    """Point-to-model distances (N_k,), metres, of every used observation, per calibrated serial."""
    models = camera_models(result, intrinsics)
    cubes = {pose.position: pose.T_reference_from_cube for pose in result.cube_poses}
    distances: dict[str, list[np.ndarray]] = {serial: [] for serial in models}
    for observation in used_observations(observations, result):
        points = models[observation.serial].to_reference(observation.points)
        distances[observation.serial].append(cube_surface_distances(points, cubes[observation.position], result.edge_m))
    return distances


def histogram_edges(distances: Sequence[np.ndarray], bins: int = DEFAULT_BINS) -> np.ndarray:
    """Common bin edges (bins + 1,), metres, for per-camera distances (N_c,) (see ``ResidualHistograms``)."""
    if bins < 1:
        raise CalibrationError(f"histogram bins must be >= 1, got {bins}")
    tops = [float(np.quantile(d, TOP_QUANTILE)) for d in distances if len(d)]
    steps = np.ceil(round(float(np.median(tops)) / BIN_EDGE_STEP_M, 9)) if tops else 1.0
    return np.linspace(0.0, max(steps, 1.0) * BIN_EDGE_STEP_M, bins + 1)


def model_residuals(
    observations: Iterable[CubeObservation],
    result: CalibrationResult,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    bins: int = DEFAULT_BINS,
) -> ResidualHistograms:
    """Histograms of point-to-model distances per calibrated camera (see the module docstring).

    ``observations``: the cube fits ``result`` was computed from (camera frames, metres);
    ``intrinsics``: serial -> depth intrinsics, for the global method's depth fields.
    """
    per_camera = camera_distances(observations, result, intrinsics)
    merged = {serial: np.concatenate(chunks) for serial, chunks in per_camera.items() if chunks}
    edges = histogram_edges(list(merged.values()), bins)
    cameras = []
    for camera in result.cameras:
        distances = merged.get(camera.serial)
        if distances is None:
            continue
        counts, _ = np.histogram(np.minimum(distances, edges[-1]), edges)
        median, p95 = np.quantile(distances, [MEDIAN, P95])
        cameras.append(
            CameraResiduals(
                camera.serial,
                camera.row,
                camera.col,
                counts,
                float(median),
                float(p95),
                len(distances),
                len(per_camera[camera.serial]),
            )
        )
    return ResidualHistograms(edges, tuple(cameras))


@dataclass(frozen=True, slots=True, eq=False)
class MergedCloud:
    """Points of several cameras in the reference frame.

    ``points_reference`` (N, 3) metres; ``owners`` (N,) index into ``serials`` of the camera each
    point came from; ``serials`` the cameras in the order the models were given (booth order).
    """

    points_reference: np.ndarray
    owners: np.ndarray
    serials: tuple[str, ...]


def merge_cloud(
    sources: Iterable[tuple[str, np.ndarray]],
    models: Mapping[str, CameraModel],
    max_points: int = DEFAULT_CLOUD_POINTS,
    seed: int = DEFAULT_SEED,
) -> MergedCloud:
    """The points of every source in the reference frame, at most ``max_points`` of them.

    ``sources``: ``(serial, points_camera)`` pairs, points (N_k, 3) metres in that camera's frame as
    measured (e.g. an observation's face points); sources of cameras without a model are left out.
    Above ``max_points`` a seeded uniform subsample is kept, so each camera keeps its share.
    """
    if max_points < 1:
        raise CalibrationError(f"merge_cloud: max_points must be >= 1, got {max_points}")
    serials = tuple(models)
    index = {serial: i for i, serial in enumerate(serials)}
    kept = [
        (serial, _check_points(points, f"camera {serial}: points")) for serial, points in sources if serial in index
    ]
    sizes = np.array([len(points) for _, points in kept], dtype=np.int64)
    total = int(sizes.sum())
    chosen = np.arange(total)
    if total > max_points:
        chosen = np.sort(np.random.default_rng(seed).choice(total, size=max_points, replace=False))
    starts = np.concatenate([[0], np.cumsum(sizes)])
    bounds = np.searchsorted(chosen, starts)  # chosen[bounds[k]:bounds[k + 1]] fall in source k
    chunks, owners = [np.empty((0, 3))], [np.empty(0, dtype=np.int64)]
    for k, (serial, points) in enumerate(kept):
        local = chosen[bounds[k] : bounds[k + 1]] - starts[k]
        if len(local):
            chunks.append(models[serial].to_reference(points[local]))
            owners.append(np.full(len(local), index[serial], dtype=np.int64))
    return MergedCloud(np.concatenate(chunks), np.concatenate(owners), serials)


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise CalibrationError(f"{name}: expected shape (N, 3), got {array.shape}")
    return array

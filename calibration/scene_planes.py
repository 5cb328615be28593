"""The booth's large planes (floor, walls, ceiling) as one camera sees them, and their association.

The cube covers a small part of each depth image; the floor and the enclosure's walls cover most of
the rest, and they are planar. Per observation, a seeded subsample of the depth pixels outside the
cube (and a margin round it) is lifted to the camera's depth frame and Open3D's RANSAC
(``segment_plane``) peels off up to ``max_planes`` planes, each kept only if it holds a good share
of the sample. Every plane keeps a subsample of its inliers with their depth pixels: the global
solve corrects those points with the camera's depth field like the cube's face points and asks
every camera's points of one physical plane to lie on one common plane (``calibration.refinement``),
which constrains the field across the whole image and the depth scale.

Planes follow the Hesse form ``normal . p = offset_m`` with the unit normal pointing to the side
the camera is on, so ``-offset_m`` is the camera's distance to the plane in its own frame.

Not every large flat-looking surface is a plane to pin a depth field to: a curtain has folds, a
wall may be two panels with a seam, a door may stand ajar or move between captures, an open side
shows whatever is behind it. :func:`screen_planes` keeps only what behaves like a flat, fixed
surface, judged against the sensor's own physics rather than tuned thresholds:

- Flatness, per view. Stereo depth noise grows as ``z^2`` (a disparity error of fixed size), so a
  point's distance to a plane it lies on scatters by ``a z |n . p|`` (the depth error projected on
  the normal). The camera's coefficient ``a`` is measured on the cube's faces, flat by
  construction, in the same observations (:func:`stereo_noise`). A plane whose points scatter
  more than ``max_noise_ratio`` times that is not flat. Noise is independent from point to point,
  so the product of a point's residual with its image neighbours' mean has zero expectation for a
  flat surface; its mean estimates the variance of what is *structured* (folds, a seam, a bow).
  The sensor's own depth error is structured too (D4xx non-flatness, about 0.1 % of depth RMS),
  so a plane fails only when the structure is significantly above ``max_structure`` of its depth.
- Consistency. One camera's views of one plane at different cube positions share the camera's
  pose: they must agree within their fit's noise and the structure allowed (a moved curtain or
  door does not). Different cameras' views, placed with the starting poses, must agree within
  what those poses' errors allow (``start_rotation_deg``, ``start_translation_m``), else the plane
  (or the one camera that disagrees, when at least two others agree) is left out.

What fails is reported (:class:`calibration.result.RejectedPlane`) with the reason.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from calibration.camera_model import Intrinsics, depth_image_to_points
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.result import RejectedPlane
from calibration.transforms import apply_transform

PLANE_POINTS_MIN = 3  # a plane through fewer points is undefined
RANSAC_SAMPLE = 3  # points per RANSAC hypothesis: the fewest that define a plane
# Open3D's RANSAC draws from its own global generator; seeding it from the caller's makes a run
# repeatable, but its parallel loop may still pick another near-equal hypothesis. Re-selecting the
# inliers against their least-squares plane until they no longer change ends on the same plane and
# the same inliers from any nearby start (3-5 rounds on the booth's planes).
SEED_LIMIT = 2**31 - 1
MAX_REFIT_ROUNDS = 10
# Grouping planes of several cameras in the reference frame: the graph solution is within ~0.3 deg /
# 15 mm and depth scales within 1 %, which moves a plane 3 m away by up to ~50 mm; distinct planes of a
# booth are at right angles or metres apart.
GROUP_MAX_ANGLE_DEG = 10.0
GROUP_MAX_OFFSET_M = 0.15
MIN_PLANE_CAMERAS = 2  # a plane one camera sees ties it to no other camera
M_TO_MM = 1000.0
NOISE_FACE_MIN_POINTS = 10  # a face with fewer points says nothing about the noise


@dataclass(frozen=True, slots=True)
class ScenePlaneParams:
    """How planes are found outside the cube; metres unless named otherwise.

    ``sample_points`` depth pixels (seeded subsample) outside the cube mask grown by
    ``cube_margin_px``, nearer than ``max_depth_m`` and off depth edges (a 3 x 3 depth range above
    ``edge_jump`` of the depth) go into RANSAC; it looks for up to
    ``max_planes`` planes (0: none) with ``ransac_iterations`` hypotheses and inliers within
    ``distance_threshold_m``; a plane needs ``min_inlier_fraction`` of the sample. Each plane keeps
    at most ``max_points_per_plane`` inliers (seeded subsample), which bounds what crosses process
    boundaries per observation.
    """

    max_planes: int = 3  # the floor and the two walls a corner camera faces
    sample_points: int = 5000  # ~1 in 70 pixels of a 848 x 480 image: plenty for planes filling 10-40 % of it
    ransac_iterations: int = 200  # a 20 % plane is hit with probability 1 - (1 - 0.2^3)^200 = 0.8 per try
    distance_threshold_m: float = 0.03  # ~2.5 sigma of D415 depth noise at 2.5-3 m, where the far walls are
    min_inlier_fraction: float = 0.1  # a pillar face (~4 % of the image) is no plane to rely on
    max_points_per_plane: int = 400
    cube_margin_px: int = 8  # the cube mask is eroded; its silhouette's flying pixels lie within this
    max_depth_m: float = 4.0  # beyond the booth's enclosure: through an open side, nothing to trust
    edge_jump: float = 0.03  # 9 cm at 3 m: above D4xx noise and a floor seen at grazing angles, below a pillar's step

    def __post_init__(self) -> None:
        if self.max_planes < 0 or self.ransac_iterations < 1 or self.cube_margin_px < 0:
            raise CalibrationError(
                "ScenePlaneParams needs max_planes >= 0, ransac_iterations >= 1 and cube_margin_px >= 0"
            )
        if min(self.sample_points, self.max_points_per_plane) < PLANE_POINTS_MIN:
            raise CalibrationError(
                f"ScenePlaneParams needs sample_points and max_points_per_plane >= {PLANE_POINTS_MIN}"
            )
        for name in ("distance_threshold_m", "max_depth_m", "edge_jump"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"ScenePlaneParams.{name} must be finite and > 0, got {value}")
        if not 0 < self.min_inlier_fraction <= 1:
            raise CalibrationError(f"ScenePlaneParams.min_inlier_fraction={self.min_inlier_fraction} not in (0, 1]")


@dataclass(frozen=True, slots=True, eq=False, weakref_slot=True)
class ScenePlane:
    """One large plane of the scene in a camera's depth frame.

    ``normal`` (3,) unit, towards the camera; ``offset_m`` with ``normal . p = offset_m`` on the
    plane; ``points`` (N, 3) metres, a subsample of its inliers as feature extraction measured them
    (recorded depth times booth.toml's factor); ``pixels`` (N, 2) their depth pixels (column, row);
    ``rms_m`` the RMS distance of all its inliers to the plane; ``inliers`` how many sampled points
    it held before subsampling.
    """

    normal: np.ndarray
    offset_m: float
    points: np.ndarray
    pixels: np.ndarray
    rms_m: float
    inliers: int

    def transformed(self, new_from_old: np.ndarray) -> ScenePlane:
        """The plane and its points in another frame (4, 4 rigid ``new_from_old``); pixels are kept
        as measured."""
        normal = new_from_old[:3, :3] @ self.normal
        offset = self.offset_m + float(normal @ new_from_old[:3, 3])
        points = apply_transform(new_from_old, self.points)
        return ScenePlane(normal, offset, points, self.pixels, self.rms_m, self.inliers)


def fit_plane(points: np.ndarray, towards: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane through points (N, 3): unit normal (3,) on the side of ``towards`` (3,),
    offset and RMS distance of the points, metres."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < PLANE_POINTS_MIN:
        raise CalibrationError(f"fit_plane: need points of shape (N >= {PLANE_POINTS_MIN}, 3), got {points.shape}")
    centroid = points.mean(axis=0)
    normal = np.linalg.svd(points - centroid, full_matrices=False)[2][2]
    if normal @ (np.asarray(towards, dtype=np.float64) - centroid) < 0:
        normal = -normal
    distances = (points - centroid) @ normal
    return normal, float(normal @ centroid), float(np.sqrt(np.mean(distances**2)))


def pixel_uv(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Depth pixels (N, 2) (column, row) normalised to [0, 1] over the image, as the depth field
    (``calibration.depth_model``) takes them."""
    size = np.array([intrinsics.width - 1, intrinsics.height - 1], dtype=np.float64)
    return np.asarray(pixels, dtype=np.float64) / size


def plane_in_frame(normal: np.ndarray, offset_m: float, a_from_b: np.ndarray) -> tuple[np.ndarray, float]:
    """A plane ``normal . p = offset_m`` of frame b in frame a (``a_from_b`` (4, 4) rigid)."""
    rotated = a_from_b[:3, :3] @ np.asarray(normal, dtype=np.float64)
    return rotated, float(offset_m + rotated @ a_from_b[:3, 3])


def find_scene_planes(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    exclude: np.ndarray,
    params: ScenePlaneParams,
    rng: np.random.Generator,
) -> tuple[ScenePlane, ...]:
    """The large planes in a depth image (H, W) metres (0 = no data), outside ``exclude`` (H, W) bool.

    Largest plane first; empty when ``params.max_planes`` is 0 or nothing planar fills enough of
    the image. Points are in the depth frame of ``intrinsics``.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    exclude = np.asarray(exclude, dtype=bool)
    if exclude.shape != depth_m.shape:
        raise CalibrationError(f"scene planes: mask {exclude.shape} does not match depth image {depth_m.shape}")
    if params.max_planes == 0:
        return ()
    size = 2 * params.cube_margin_px + 1
    grown = cv2.dilate(exclude.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)
    valid = depth_m > 0
    # Depth edges: a pixel whose 3 x 3 neighbourhood spans more than edge_jump of its depth may
    # mix the two surfaces (a flying pixel, in front of the farther one); no data does not count.
    window = np.ones((3, 3), np.uint8)
    nearest = cv2.erode(np.where(valid, depth_m, np.inf).astype(np.float32), window)
    farthest = cv2.dilate(depth_m.astype(np.float32), window)
    edges = farthest - nearest > params.edge_jump * depth_m
    candidates = np.flatnonzero((depth_m <= params.max_depth_m) & ~grown & valid & ~edges)
    if len(candidates) < PLANE_POINTS_MIN:
        return ()
    chosen = np.zeros(depth_m.size, dtype=bool)
    chosen[rng.choice(candidates, min(params.sample_points, len(candidates)), replace=False)] = True
    points, pixels = depth_image_to_points(intrinsics, depth_m, chosen.reshape(depth_m.shape))
    needed = max(int(np.ceil(params.min_inlier_fraction * len(points))), PLANE_POINTS_MIN)
    # Each plane keeps its inliers of lowest key, a random order fixed before RANSAC: should the
    # re-selection end on an inlier set one point larger (it can, either way), all but one of the
    # kept points are the same.
    keys = rng.random(len(points))
    found: list[tuple[np.ndarray, float, np.ndarray]] = []  # normal, offset, inlier indices
    remaining = np.arange(len(points))
    while len(found) < params.max_planes and len(remaining) >= needed:
        o3d.utility.random.seed(int(rng.integers(SEED_LIMIT)))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining]))
        _, hypothesis = cloud.segment_plane(params.distance_threshold_m, RANSAC_SAMPLE, params.ransac_iterations)
        inliers = np.sort(remaining[np.asarray(hypothesis, dtype=np.int64)])
        for _ in range(MAX_REFIT_ROUNDS):
            if len(inliers) < needed:
                break
            normal, offset, _ = fit_plane(points[inliers], np.zeros(3))
            near = np.abs(points[remaining] @ normal - offset) < params.distance_threshold_m
            previous, inliers = inliers, remaining[near]
            if np.array_equal(previous, inliers):
                break
        if len(inliers) < needed:
            break
        found.append((normal, offset, inliers))
        remaining = np.setdiff1d(remaining, inliers, assume_unique=True)
    planes = []
    for k, (_, _, inliers) in enumerate(found):
        # Points near another plane too lie along a corner (a wall's foot within the threshold of the
        # floor); they sit up to the threshold off this plane, all on one side, and would tilt it.
        near_other = np.zeros(len(inliers), dtype=bool)
        for j, (normal, offset, _) in enumerate(found):
            if j != k:
                near_other |= np.abs(points[inliers] @ normal - offset) < params.distance_threshold_m
        inliers = inliers[~near_other]
        if len(inliers) < needed:
            continue
        normal, offset, rms = fit_plane(points[inliers], np.zeros(3))
        kept = np.sort(inliers[np.argsort(keys[inliers], kind="stable")[: params.max_points_per_plane]])
        planes.append(ScenePlane(normal, offset, points[kept], pixels[kept], rms, len(inliers)))
    return tuple(sorted(planes, key=lambda plane: -plane.inliers))


def associate_planes(
    normals: np.ndarray,
    offsets_m: np.ndarray,
    weights: np.ndarray,
    max_angle_deg: float,
    max_offset_m: float,
) -> np.ndarray:
    """Cluster planes given in one frame into physical planes; returns a label (P,) per plane.

    ``normals`` (P, 3) unit and ``offsets_m`` (P,) in the Hesse form, each normal towards its own
    camera (cameras on one side of a wall see it with the same normal); ``weights`` (P,) e.g.
    inlier counts. Greedy, heaviest first: a plane joins the first cluster whose weighted mean
    normal is within ``max_angle_deg`` and mean offset within ``max_offset_m``, else starts one.
    Labels are numbered by cluster weight, heaviest 0.
    """
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    offsets_m = np.asarray(offsets_m, dtype=np.float64).ravel()
    weights = np.asarray(weights, dtype=np.float64).ravel()
    if not len(normals) == len(offsets_m) == len(weights):
        raise CalibrationError(
            f"associate_planes: {len(normals)} normals, {len(offsets_m)} offsets, {len(weights)} weights"
        )
    cos_limit = np.cos(np.radians(max_angle_deg))
    labels = np.full(len(normals), -1, dtype=np.int64)
    sums: list[np.ndarray] = []  # per cluster: weighted sum of (normal, offset) and the weight
    for index in np.argsort(-weights, kind="stable"):
        for label, total in enumerate(sums):
            mean_normal = total[:3] / np.linalg.norm(total[:3])
            near = abs(offsets_m[index] - total[3] / total[4]) <= max_offset_m
            if near and normals[index] @ mean_normal >= cos_limit:
                labels[index] = label
                break
        else:
            labels[index] = len(sums)
            sums.append(np.zeros(5))
        sums[labels[index]] += weights[index] * np.append(np.append(normals[index], offsets_m[index]), 1.0)
    order = np.argsort([-total[4] for total in sums], kind="stable")
    renumber = np.empty(len(order), dtype=np.int64)
    renumber[order] = np.arange(len(order))
    return renumber[labels] if len(labels) else labels


def group_planes(
    planes: Mapping[str, Sequence[ScenePlane]],
    poses: Mapping[str, np.ndarray],
    scales: Mapping[str, float],
    max_angle_deg: float = GROUP_MAX_ANGLE_DEG,
    max_offset_m: float = GROUP_MAX_OFFSET_M,
    min_cameras: int = MIN_PLANE_CAMERAS,
) -> list[dict[str, list[ScenePlane]]]:
    """Every camera's planes, brought into the reference frame and grouped into physical planes.

    ``planes``: serial -> that camera's planes (from any of its observations); cameras without a
    pose in ``poses`` (serial -> ``T_reference_from_camera`` (4, 4)) are left out; ``scales``
    (serial -> depth scale, default 1) scale a plane's offset as they scale depth. Returns the
    groups seen by at least ``min_cameras`` cameras, heaviest (most inliers) first, each as
    serial -> its planes in that group.
    """
    entries = [(serial, plane) for serial, own in planes.items() if serial in poses for plane in own]
    if not entries:
        return []
    moved = [
        plane_in_frame(plane.normal, plane.offset_m * scales.get(serial, 1.0), poses[serial])
        for serial, plane in entries
    ]
    labels = associate_planes(
        np.array([normal for normal, _ in moved]),
        np.array([offset for _, offset in moved]),
        np.array([plane.inliers for _, plane in entries]),
        max_angle_deg,
        max_offset_m,
    )
    groups: list[dict[str, list[ScenePlane]]] = [{} for _ in range(int(labels.max()) + 1)]
    for label, (serial, plane) in zip(labels, entries, strict=True):
        groups[label].setdefault(serial, []).append(plane)
    return [group for group in groups if len(group) >= min_cameras]



# --------------------------------------------------------------------------------------------
# Which planes to trust (see the module docstring)


@dataclass(frozen=True, slots=True)
class PlaneCheckParams:
    """What a scene plane must show to be used in the solve; see the module docstring.

    ``max_noise_ratio``: its points' RMS distance to it over the stereo noise the cube's faces show
    at their depth; ``max_structure``: the spatially coherent part of that distance (folds, seams,
    bows) relative to depth, which must not be significantly (``significance`` standard errors)
    above it; ``neighbours``: image neighbours per point in the structure estimate.
    ``start_rotation_deg`` / ``start_translation_m``: how far the starting poses that place the
    cameras' views of one plane together may be off.
    """

    # Walls are further and less textured for the projector than the cube: their disparity noise
    # may be up to twice the cube's at the same depth; beyond 2.5x a surface is rough or not one.
    max_noise_ratio: float = 2.5
    # 2.5x D4xx non-flatness (0.1 % of depth RMS, DESIGN.md section 6). A sensor error of RMS e
    # (tilt, ripple, bowl, fixed pattern, disparity offset) leaves up to about e of structure on a
    # flat wall (0.18 % at e = 0.15 %); a wall bulging 3 cm at 2 m shows 0.33 %, a curtain more.
    max_structure: float = 0.0025
    neighbours: int = 8
    significance: float = 2.0  # a flat wall exactly at the limit fails about 1 time in 40
    # The rigid + scale solution that places the planes is 0.2-0.35 deg / 5-17 mm off on the virtual
    # booth's sets (README), the paper's graph solution up to 0.35 deg / 17 mm: bounds with margin.
    start_rotation_deg: float = 0.5
    start_translation_m: float = 0.02

    def __post_init__(self) -> None:
        for name in ("max_noise_ratio", "max_structure", "significance", "start_rotation_deg", "start_translation_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"PlaneCheckParams.{name} must be finite and > 0, got {value}")
        if self.neighbours < 1:
            raise CalibrationError(f"PlaneCheckParams.neighbours must be >= 1, got {self.neighbours}")


@dataclass(frozen=True, slots=True)
class PlaneFlatness:
    """How flat one view of a plane is: ``depth_m`` its points' median depth; ``noise_ratio`` their
    RMS distance to it over the stereo noise expected there; ``structure`` / ``structure_sigma``
    the RMS of the spatially coherent part of that distance relative to depth, and the standard
    error of its square (relative depth squared)."""

    depth_m: float
    noise_ratio: float
    structure: float
    structure_sigma: float


def stereo_noise(observations: Iterable[CubeObservation]) -> dict[str, float]:
    """Per camera, ``a`` (1/m) in the stereo noise ``a z |n . p|`` of a point's distance to a plane
    ``n . p = d`` it lies on (depth noise ``a z^2`` projected on the normal), measured on its cube
    faces: the median over its observations of their points' RMS distance to their own face
    plane, normalised by ``z |n . p|``."""
    per_view: dict[str, list[float]] = {}
    for observation in observations:
        residual_sq = expected_sq = 0.0
        for face in observation.faces:
            points = face.points
            if len(points) < NOISE_FACE_MIN_POINTS:
                continue
            residual_sq += float(np.sum(((points - face.centroid) @ face.normal) ** 2))
            expected_sq += float(np.sum((points[:, 2] * np.abs(points @ face.normal)) ** 2))
        if expected_sq > 0:
            per_view.setdefault(observation.serial, []).append(np.sqrt(residual_sq / expected_sq))
    return {serial: float(np.median(values)) for serial, values in per_view.items()}


def plane_flatness(plane: ScenePlane, noise_coefficient: float, neighbours: int = 8) -> PlaneFlatness:
    """The flatness of one camera's view of a plane (see :class:`PlaneFlatness`), its points refitted;
    ``noise_coefficient`` is the camera's ``a`` from :func:`stereo_noise` (1/m)."""
    depth, scatter, structure, structure_sigma = _flatness_statistics(plane, neighbours)
    return PlaneFlatness(depth, scatter / noise_coefficient, structure, structure_sigma)


# A plane's statistics do not depend on poses or on which observations take part, but the solve
# screens the planes again for every problem it builds (folds, refits): computed once per plane.
_FLATNESS: weakref.WeakKeyDictionary[ScenePlane, dict[int, tuple[float, float, float, float]]] = (
    weakref.WeakKeyDictionary())


def _flatness_statistics(plane: ScenePlane, neighbours: int) -> tuple[float, float, float, float]:
    """Median depth, RMS residual over ``z |d|`` (the noise ratio times ``a``), the coherent
    structure (relative) and the standard error of its square."""
    known = _FLATNESS.setdefault(plane, {})
    if neighbours in known:
        return known[neighbours]
    points = np.asarray(plane.points, dtype=np.float64)
    normal, offset, _ = fit_plane(points, np.zeros(3))
    residuals = points @ normal - offset
    depth = float(np.median(points[:, 2]))
    scale = np.maximum(points[:, 2] * abs(offset), np.finfo(float).tiny)
    scatter = float(np.sqrt(np.mean((residuals / scale) ** 2)))
    k = min(neighbours, len(points) - 1)
    structure, sigma = 0.0, np.inf
    if k >= 1:
        _, index = cKDTree(plane.pixels).query(plane.pixels, k=k + 1)
        # Each point's residual times its neighbours' mean: zero on average for independent noise,
        # the variance of the coherent part otherwise. Neighbourhoods overlap: about twice the variance.
        products = residuals * residuals[index[:, 1:]].mean(axis=1)
        structure = np.sqrt(max(float(products.mean()), 0.0)) / depth
        sigma = float(products.std() * np.sqrt(2.0 / len(products))) / depth**2
    known[neighbours] = (depth, scatter, structure, sigma)
    return known[neighbours]


def flatness_reason(flatness: PlaneFlatness, params: PlaneCheckParams) -> str | None:
    """Why a view of a plane is not flat enough to trust, or None."""
    if flatness.noise_ratio > params.max_noise_ratio:
        return (f"not flat: its points scatter {flatness.noise_ratio:.1f}x the stereo noise expected at "
                f"{flatness.depth_m:.1f} m (at most {params.max_noise_ratio:g}x)")
    excess = flatness.structure**2 - params.significance * flatness.structure_sigma
    if excess > params.max_structure**2:
        return (f"not flat: folds or steps of {flatness.structure * flatness.depth_m * M_TO_MM:.0f} mm RMS "
                f"({flatness.structure * 100:.2f} % of its {flatness.depth_m:.1f} m depth; a flat surface seen "
                f"through the sensor's own error shows under {params.max_structure * 100:.1f} %)")
    return None


@dataclass(frozen=True, slots=True)
class PlaneScreening:
    """The outcome of :func:`screen_planes`: ``groups`` of views to use, heaviest first, each as
    serial -> that camera's views of one physical plane; ``rejected`` what was left out and why."""

    groups: list[dict[str, list[ScenePlane]]]
    rejected: tuple[RejectedPlane, ...]


@dataclass(frozen=True, slots=True, eq=False)
class _View:
    """One camera's view of a plane (or several merged), placed in the reference frame with the
    starting pose and scale: ``camera_m`` the camera's centre, ``spread_m`` the RMS distance of the
    points from their centroid, ``angle_sigma_rad`` / ``offset_sigma_m`` the fit's standard errors."""

    serial: str
    planes: tuple[ScenePlane, ...]
    normal: np.ndarray
    centroid: np.ndarray
    camera_m: np.ndarray
    depth_m: float
    spread_m: float
    angle_sigma_rad: float
    offset_sigma_m: float

    @property
    def weight(self) -> int:
        return sum(plane.inliers for plane in self.planes)

    @property
    def offset_m(self) -> float:
        return float(self.normal @ self.centroid)


def _place(serial: str, plane: ScenePlane, pose: np.ndarray, scale: float) -> _View:
    points = apply_transform(pose, plane.points * scale)
    normal, _ = plane_in_frame(plane.normal, plane.offset_m * scale, pose)
    centroid = points.mean(axis=0)
    spread = max(float(np.sqrt(np.mean(np.sum((points - centroid) ** 2, axis=1)))), np.finfo(float).tiny)
    offset_sigma = plane.rms_m * scale / np.sqrt(max(plane.inliers, 1))
    depth = float(np.median(plane.points[:, 2])) * scale
    return _View(serial, (plane,), normal, centroid, pose[:3, 3], depth, spread, offset_sigma / spread, offset_sigma)


def _merged(views: Sequence[_View]) -> _View:
    """Views as one estimate of the plane, weighted by their inliers."""
    if len(views) == 1:
        return views[0]
    weights = np.array([view.weight for view in views], dtype=np.float64)
    weights /= weights.sum()
    normal = weights @ np.array([view.normal for view in views])
    normal /= np.linalg.norm(normal)
    count = np.sqrt(len(views))
    return _View(
        views[0].serial,
        tuple(plane for view in views for plane in view.planes),
        normal,
        weights @ np.array([view.centroid for view in views]),
        weights @ np.array([view.camera_m for view in views]),
        float(weights @ [view.depth_m for view in views]),
        float(weights @ [view.spread_m for view in views]),
        float(weights @ [view.angle_sigma_rad for view in views]) / count,
        float(weights @ [view.offset_sigma_m for view in views]) / count,
    )


def _deviation(view: _View, other: _View) -> tuple[float, float]:
    """Angle (rad) between two estimates of a plane, and the distance (m) of the first's centroid
    from the second (planes that tilt apart differ by place)."""
    angle = float(np.arccos(np.clip(view.normal @ other.normal, -1.0, 1.0)))
    return angle, float(abs(other.normal @ (view.centroid - other.centroid)))


Tolerance = Callable[[_View, _View], tuple[float, float]]


def _disagreeing(members: list[_View], tolerance: Tolerance) -> tuple[list[_View], list[tuple[_View, float, float]]]:
    """Estimates of one plane that agree, and those that do not with the angle (rad) and distance
    (m) by which they miss the rest. Each is compared with the others merged, against
    ``tolerance(member, others)`` (allowed angle, distance); the worst is dropped while beyond it.
    Of two that disagree, neither can be trusted."""
    kept, dropped = list(members), []
    while len(kept) >= 2:
        misses = []
        for k, member in enumerate(kept):
            others = _merged([other for j, other in enumerate(kept) if j != k])
            angle, distance = _deviation(member, others)
            allowed_angle, allowed_distance = tolerance(member, others)
            misses.append((max(angle / allowed_angle, distance / allowed_distance), angle, distance))
        worst = int(np.argmax([ratio for ratio, _, _ in misses]))
        if misses[worst][0] <= 1:
            break
        if len(kept) == 2:
            dropped += [(member, angle, distance) for member, (_, angle, distance) in zip(kept, misses, strict=True)]
            return [], dropped
        dropped.append((kept.pop(worst), misses[worst][1], misses[worst][2]))
    return kept, dropped


def _consistent(views: Sequence[_View], params: PlaneCheckParams) -> tuple[list[_View], list[tuple[_View, str]]]:
    """A physical plane's views that agree, within each camera, then across cameras; the others
    with the reason."""
    failed: list[tuple[_View, str]] = []
    k, structure = params.significance, params.max_structure

    def same_camera(view: _View, others: _View) -> tuple[float, float]:
        # No pose error between one camera's views: only the fits' noise, and the sensor's own
        # structure seen over the different parts of the wall the cube leaves in view.
        return (structure * view.depth_m / view.spread_m + k * np.hypot(view.angle_sigma_rad, others.angle_sigma_rad),
                structure * view.depth_m + k * np.hypot(view.offset_sigma_m, others.offset_sigma_m))

    cameras = []
    for serial in sorted({view.serial for view in views}):
        kept, dropped = _disagreeing([view for view in views if view.serial == serial], same_camera)
        failed += [
            (view, f"moved between captures: camera {serial}'s views of it differ by {np.degrees(angle):.2f} deg / "
                   f"{distance * M_TO_MM:.0f} mm")
            for view, angle, distance in dropped
        ]
        if kept:
            cameras.append(_merged(kept))
    rotation = np.radians(params.start_rotation_deg)

    def across_cameras(view: _View, others: _View) -> tuple[float, float]:
        share = np.sqrt(1 + 1 / max(len(cameras) - 1, 1))  # the others' mean pose errs too
        lever = float(np.linalg.norm(view.centroid - view.camera_m))
        return (share * rotation + structure * view.depth_m / view.spread_m,
                share * (params.start_translation_m + rotation * lever) + structure * view.depth_m)

    kept, dropped = _disagreeing(cameras, across_cameras)
    for camera, angle, distance in dropped:
        reason = (f"cameras disagree: camera {camera.serial}'s view of it is {np.degrees(angle):.2f} deg / "
                  f"{distance * M_TO_MM:.0f} mm off the others', more than the starting poses allow "
                  f"({params.start_rotation_deg:g} deg / {params.start_translation_m * M_TO_MM:.0f} mm)")
        failed.append((camera, reason))
    return kept, failed


def _associate(views: Sequence[_View], max_angle_deg: float, max_offset_m: float) -> list[list[_View]]:
    """Views grouped into physical planes (:func:`associate_planes`), heaviest group first."""
    if not views:
        return []
    labels = associate_planes(
        np.array([view.normal for view in views]),
        np.array([view.offset_m for view in views]),
        np.array([view.weight for view in views]),
        max_angle_deg,
        max_offset_m,
    )
    return [[view for view, label in zip(views, labels, strict=True) if label == k] for k in range(labels.max() + 1)]


def _reports(
    failed: Sequence[tuple[_View, str]], max_angle_deg: float, max_offset_m: float
) -> tuple[RejectedPlane, ...]:
    """Failed views aggregated per physical plane and kind of reason (the reason's text up to its
    colon); each report gives the reason of its heaviest view."""
    reports = []
    for kind in sorted({reason.split(":")[0] for _, reason in failed}):
        mine = [(view, reason) for view, reason in failed if reason.split(":")[0] == kind]
        reasons = {id(view): reason for view, reason in mine}
        for members in _associate([view for view, _ in mine], max_angle_deg, max_offset_m):
            merged = _merged(members)
            heaviest = max(members, key=lambda view: view.weight)
            serials = tuple(sorted({view.serial for view in members}))
            count = sum(len(view.planes) for view in members)
            reports.append(RejectedPlane(merged.normal, merged.offset_m, serials, count, reasons[id(heaviest)]))
    return tuple(sorted(reports, key=lambda report: -report.observations))


def _parallel_pairs(planes: Sequence[ScenePlane], max_angle_deg: float, max_offset_m: float) -> dict[int, str]:
    """Planes of one view that would be one physical plane (parallel and near, as grouping judges)
    with the reason: where one plane is expected the camera sees two surfaces, a curtain's crests
    and troughs, a recess or a second panel. Index -> reason."""
    cos_limit = np.cos(np.radians(max_angle_deg))
    reasons = {}
    for i, first in enumerate(planes):
        for j in range(i + 1, len(planes)):
            second = planes[j]
            gap = abs(first.offset_m - second.offset_m)
            if first.normal @ second.normal >= cos_limit and gap <= max_offset_m:
                reason = (f"not flat: two parallel surfaces {gap * M_TO_MM:.0f} mm apart in one view "
                          "(folds, a recess, a step or a second panel)")
                reasons[i] = reasons[j] = reason
    return reasons


def screen_planes(
    observations: Iterable[CubeObservation],
    poses: Mapping[str, np.ndarray],
    scales: Mapping[str, float],
    params: PlaneCheckParams = PlaneCheckParams(),  # frozen, so one shared default is safe
    min_cameras: int = MIN_PLANE_CAMERAS,
    max_angle_deg: float = GROUP_MAX_ANGLE_DEG,
    max_offset_m: float = GROUP_MAX_OFFSET_M,
) -> PlaneScreening:
    """The observations' scene planes that pass the flatness and consistency checks (module
    docstring), grouped into physical planes in the reference frame like :func:`group_planes`,
    and those that failed, aggregated per physical plane and reason.

    ``poses``: serial -> ``T_reference_from_camera`` (4, 4) starting pose (cameras without one
    are left out); ``scales``: serial -> depth scale (default 1). Groups seen by fewer than
    ``min_cameras`` cameras are dropped without a report: they tie no camera to another.
    """
    observations = [o for o in observations if o.serial in poses and o.scene_planes]
    noise = stereo_noise(observations)
    failed: list[tuple[_View, str]] = []
    passed: list[_View] = []
    for observation in observations:
        serial = observation.serial
        doubled = _parallel_pairs(observation.scene_planes, max_angle_deg, max_offset_m)
        for index, plane in enumerate(observation.scene_planes):
            view = _place(serial, plane, poses[serial], scales.get(serial, 1.0))
            reason = doubled.get(index) or flatness_reason(
                plane_flatness(plane, noise.get(serial, np.inf), params.neighbours), params
            )
            if reason is None:
                passed.append(view)
            else:
                failed.append((view, reason))
    groups = []
    for members in _associate(passed, max_angle_deg, max_offset_m):
        kept, dropped = _consistent(members, params)
        failed += dropped
        by_camera = {camera.serial: list(camera.planes) for camera in kept}
        if len(by_camera) >= min_cameras:
            groups.append(by_camera)
    return PlaneScreening(groups, _reports(failed, max_angle_deg, max_offset_m))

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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from calibration.camera_model import Intrinsics, depth_image_to_points
from calibration.errors import CalibrationError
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


@dataclass(frozen=True, slots=True, eq=False)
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

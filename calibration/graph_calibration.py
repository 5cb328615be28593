"""The paper's graph calibration (section 3.5): RANSAC + Procrustes per camera pair, rows then rows to rows.

Cameras are nodes; two cameras that saw the cube at common positions share an edge. Each edge is
estimated by RANSAC over its shared positions (a hypothesis is one position's relative pose for
one of the 24 cube symmetries; inliers are the positions whose best-symmetry relative pose agrees
within the thresholds), then Procrustes on the six model face centres and normals of the inlier
positions, scored with ``alpha * mean distance + beta * mean angle``. Intra-row: each row's
reference camera is the identity and every other camera of the row is placed by its direct edge to
it, or else by the lowest-error path within the row. Inter-row: each row is tied to the adjacent,
already placed row (row 2 to row 1, row 3 to row 2) through the lowest-error camera pair between
them. Bad data never raises: what cannot be calibrated is reported with a reason.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.transform import Rotation

from calibration.cube_symmetry import (
    consistent_relative_pose,
    cube_rotations,
    mean_pose,
    model_faces,
    resolve_against,
    resolve_labelling,
    score_relative_pose,
    symmetry_transforms,
)
from calibration.errors import CalibrationError
from calibration.metrics import (
    M_TO_MM,
    PositionReconstruction,
    camera_residuals,
    reconstruct_positions,
    table1_from_reconstructions,
)
from calibration.observation import CUBE_EDGE_M, CubeObservation, RejectedObservation
from calibration.procrustes import (
    DEFAULT_ALPHA,
    DEFAULT_BETA_M_PER_RAD,
    DEFAULT_NORMAL_WEIGHT_M,
    align_planes,
    plane_residuals,
)
from calibration.result import (
    CalibrationResult,
    CameraCalibration,
    CubePose,
    GraphLink,
    OutlierObservation,
    ResolvedSymmetry,
    UncalibratedCamera,
)
from calibration.transforms import check_transform, invert_transform

METHOD = "paper"
CUBE_POSES_STAGE = "cube_poses"  # the link of a camera placed on the cube poses, from the booth reference
MIN_PARTIAL_WITNESSES = 2  # two-face views that must agree on a cube before a third is judged by it
LOCAL_OPTIMISATION_ROUNDS = 5  # refit-and-rescore rounds after RANSAC; inlier sets settle in 1-2
# Dijkstra treats zero weights as missing edges; noise-free edges can score exactly zero.
EDGE_WEIGHT_FLOOR = 1e-12

MAX_REASONS_SHOWN = 3  # distinct rejection reasons quoted for a camera that was not calibrated


@dataclass(frozen=True, slots=True)
class GraphParams:
    """Parameters of the paper's method (its Table 2 explores similar ranges).

    ``alpha`` (dimensionless) and ``beta`` (metres per radian) weight the mean centroid distance and
    the mean normal angle in the alignment error, which is then in metres. RANSAC inlier
    thresholds apply to the cube centre and the cube rotation, within a row and between rows.
    ``max_iterations`` caps the positions that seed hypotheses (all 24 symmetries each; every
    position seeds when there are no more, so the search is exhaustive and deterministic).
    ``min_inliers`` positions must agree for an edge to count; ``seed`` drives the sampling when
    the cap applies. ``normal_weight_m`` weights normals in Procrustes (see ``align_planes``).
    """

    alpha: float = DEFAULT_ALPHA
    beta: float = DEFAULT_BETA_M_PER_RAD
    distance_threshold_mm: float = 10.0  # the paper's largest intra-row distance threshold
    angle_threshold_deg: float = 1.0  # the paper's largest intra-row angular threshold
    inter_row_distance_threshold_mm: float = 20.0  # rows see the cube from steeper, noisier angles
    inter_row_angle_threshold_deg: float = 2.0  # the paper's tightest angular threshold between rows
    max_iterations: int = 100  # the paper's largest
    # Two positions already pin the symmetry; a third lets RANSAC outvote one bad observation.
    min_inliers: int = 3
    seed: int = 0
    normal_weight_m: float = DEFAULT_NORMAL_WEIGHT_M

    def __post_init__(self) -> None:
        positive = {
            "distance_threshold_mm": self.distance_threshold_mm,
            "angle_threshold_deg": self.angle_threshold_deg,
            "inter_row_distance_threshold_mm": self.inter_row_distance_threshold_mm,
            "inter_row_angle_threshold_deg": self.inter_row_angle_threshold_deg,
        }
        for name, value in positive.items():
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"GraphParams.{name} must be finite and > 0, got {value}")
        for name, value in {"alpha": self.alpha, "beta": self.beta, "normal_weight_m": self.normal_weight_m}.items():
            if not np.isfinite(value) or value < 0:
                raise CalibrationError(f"GraphParams.{name} must be finite and >= 0, got {value}")
        if self.max_iterations < 1 or self.min_inliers < 2:
            raise CalibrationError(
                "GraphParams needs max_iterations >= 1 and min_inliers >= 2 (one position "
                "cannot tell the cube's symmetries apart)"
            )

    def thresholds(self, inter_row: bool) -> tuple[float, float]:
        """RANSAC thresholds (distance in metres, angle in radians) within a row or between rows."""
        if inter_row:
            return self.inter_row_distance_threshold_mm / M_TO_MM, np.radians(self.inter_row_angle_threshold_deg)
        return self.distance_threshold_mm / M_TO_MM, np.radians(self.angle_threshold_deg)


@dataclass(frozen=True, slots=True, eq=False)
class EdgeEstimate:
    """The relative pose of camera ``b`` in camera ``a``'s frame from their shared positions.

    ``a_from_b`` (4, 4), None when the edge is unusable, and then ``reason`` says why.
    ``distances_m``/``angles_rad`` (P,) per shared position (cube centre, rotation) under
    ``a_from_b``; ``symmetries`` (P,) int with ``a_from_cube @ S_k ~ a_from_b @ b_from_cube``.
    ``error`` is ``alpha * distance_m + beta * angle_rad`` over the inliers' model faces.
    """

    a: str
    b: str
    shared: tuple[str, ...]
    inliers: tuple[str, ...]
    a_from_b: np.ndarray | None = None
    distances_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    angles_rad: np.ndarray = field(default_factory=lambda: np.empty(0))
    symmetries: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=int))
    error: float = np.inf
    distance_m: float = np.inf
    angle_rad: float = np.inf
    reason: str | None = None

    @property
    def usable(self) -> bool:
        """True when the edge can place one camera relative to the other."""
        return self.a_from_b is not None

    @property
    def outliers(self) -> tuple[str, ...]:
        """Shared positions RANSAC dropped."""
        return tuple(p for p in self.shared if p not in set(self.inliers))

    def transform(self, parent: str, child: str) -> np.ndarray:
        """``parent_from_child`` (4, 4) for the edge's two cameras in either order."""
        if self.a_from_b is None:
            raise CalibrationError(f"edge {self.a}-{self.b} is unusable: {self.reason}")
        if (parent, child) == (self.a, self.b):
            return self.a_from_b
        if (parent, child) == (self.b, self.a):
            return invert_transform(self.a_from_b)
        raise CalibrationError(f"edge {self.a}-{self.b} does not join {parent} and {child}")

    def link(self, stage: str, parent: str, child: str) -> GraphLink:
        """This edge as a link of the calibration tree."""
        return GraphLink(
            stage=stage,
            parent=parent,
            child=child,
            inliers=self.inliers,
            outliers=self.outliers,
            error=float(self.error),
            distance_mm=float(self.distance_m * M_TO_MM),
            angle_deg=float(np.degrees(self.angle_rad)),
        )


def _stack(observations: Sequence[CubeObservation]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([o.camera_from_cube for o in observations]), np.array([o.edge_m for o in observations])


def _refit(
    a_from_cubes: np.ndarray,
    b_from_cubes: np.ndarray,
    edges_m: np.ndarray,
    symmetries: np.ndarray,
    normal_weight_m: float,
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Procrustes ``a_from_b`` on the model faces of the given positions, and the features used."""
    symmetry = np.tile(np.eye(4), (len(symmetries), 1, 1))
    symmetry[:, :3, :3] = cube_rotations()[symmetries]
    dst_centres, dst_normals = model_faces(a_from_cubes @ symmetry, edges_m)
    src_centres, src_normals = model_faces(b_from_cubes, edges_m)
    features = tuple(x.reshape(-1, 3) for x in (src_centres, src_normals, dst_centres, dst_normals))
    return align_planes(*features, normal_weight_m=normal_weight_m), features


def estimate_edge(
    a: str,
    b: str,
    observations_a: Mapping[str, CubeObservation],
    observations_b: Mapping[str, CubeObservation],
    params: GraphParams,
    inter_row: bool,
    rng: np.random.Generator,
) -> EdgeEstimate:
    """RANSAC over the shared positions, then Procrustes on the inliers (see the module docstring).

    ``observations_a``/``observations_b`` map position -> that camera's observation there.
    """
    shared = tuple(sorted(set(observations_a) & set(observations_b)))
    if len(shared) < params.min_inliers:
        return EdgeEstimate(a, b, shared, (), reason=f"only {len(shared)} shared positions (need {params.min_inliers})")
    a_from_cubes, edges_m = _stack([observations_a[p] for p in shared])
    b_from_cubes, _ = _stack([observations_b[p] for p in shared])
    return estimate_from_poses(a, b, shared, a_from_cubes, b_from_cubes, edges_m, params, inter_row, rng)


def estimate_from_poses(
    a: str,
    b: str,
    shared: tuple[str, ...],
    a_from_cubes: np.ndarray,
    b_from_cubes: np.ndarray,
    edges_m: np.ndarray,
    params: GraphParams,
    inter_row: bool,
    rng: np.random.Generator,
) -> EdgeEstimate:
    """:func:`estimate_edge` on the cube poses (P, 4, 4) both sides saw at the ``shared`` positions
    (P,), with the cube edges ``edges_m`` (P,); ``a`` may be the reference frame itself, its
    poses the cube poses other cameras fixed (see :func:`place_through_cube_poses`)."""
    distance_threshold_m, angle_threshold_rad = params.thresholds(inter_row)
    seeds = None
    if len(shared) > params.max_iterations:
        seeds = rng.choice(len(shared), params.max_iterations, replace=False)
    consensus = consistent_relative_pose(a_from_cubes, b_from_cubes, distance_threshold_m, angle_threshold_rad, seeds)
    inliers = consensus.inliers
    if inliers.sum() < params.min_inliers:
        reason = f"no cube symmetry is consistent over {params.min_inliers} of the {len(shared)} shared positions"
        return EdgeEstimate(a, b, shared, (), reason=reason)
    if consensus.ambiguous:
        reason = (
            "the shared positions cannot tell the cube's symmetries apart (the cube only changed height or "
            "yaw about one vertical line: move it sideways between captures)"
        )
        return EdgeEstimate(a, b, shared, (), reason=reason)
    symmetries = consensus.symmetries
    for _ in range(LOCAL_OPTIMISATION_ROUNDS):
        a_from_b, _ = _refit(
            a_from_cubes[inliers], b_from_cubes[inliers], edges_m[inliers], symmetries[inliers], params.normal_weight_m
        )
        symmetries, distances, angles = score_relative_pose(a_from_b, a_from_cubes, b_from_cubes)
        rescored = (distances <= distance_threshold_m) & (angles <= angle_threshold_rad)
        if rescored.sum() < params.min_inliers or np.array_equal(rescored, inliers):
            break
        inliers = rescored
    a_from_b, features = _refit(
        a_from_cubes[inliers], b_from_cubes[inliers], edges_m[inliers], symmetries[inliers], params.normal_weight_m
    )
    symmetries, distances, angles = score_relative_pose(a_from_b, a_from_cubes, b_from_cubes)
    face_distances, face_angles = plane_residuals(*features, dst_from_src=a_from_b)
    return EdgeEstimate(
        a=a,
        b=b,
        shared=shared,
        inliers=tuple(p for p, keep in zip(shared, inliers, strict=True) if keep),
        a_from_b=a_from_b,
        distances_m=distances,
        angles_rad=angles,
        symmetries=symmetries,
        error=float(params.alpha * face_distances.mean() + params.beta * face_angles.mean()),
        distance_m=float(face_distances.mean()),
        angle_rad=float(face_angles.mean()),
    )


def build_edges(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    rows: Sequence[Sequence[str]],
    params: GraphParams,
) -> dict[frozenset[str], EdgeEstimate]:
    """Every camera pair's :class:`EdgeEstimate`, keyed by the pair, for cameras with observations.

    ``observations_by_camera``: serial -> position -> observation. Pairs in different rows use the
    inter-row thresholds. Deterministic for a given ``params.seed``.
    """
    row_of = {serial: i for i, row in enumerate(rows) for serial in row}
    order = [serial for row in rows for serial in row if observations_by_camera.get(serial)]
    rng = np.random.default_rng(params.seed)
    edges = {}
    for a, b in itertools.combinations(order, 2):
        inter_row = row_of[a] != row_of[b]
        edge = estimate_edge(a, b, observations_by_camera[a], observations_by_camera[b], params, inter_row, rng)
        if edge.shared:
            edges[frozenset((a, b))] = edge
    return edges


@dataclass(frozen=True, slots=True, eq=False)
class RowSolution:
    """One row after the intra-row stage.

    ``reference`` is the row reference (None when no camera of the row saw anything);
    ``reference_from_camera`` (4, 4) per placed camera, in the row reference's frame; ``links`` the
    edges used; ``reasons`` why the row's other cameras were not placed.
    """

    reference: str | None
    reference_from_camera: dict[str, np.ndarray]
    links: tuple[GraphLink, ...]
    reasons: dict[str, str]


def _usable(edges: Mapping[frozenset[str], EdgeEstimate], a: str, b: str) -> EdgeEstimate | None:
    edge = edges.get(frozenset((a, b)))
    return edge if edge is not None and edge.usable else None


def _row_reference(
    row: Sequence[str],
    reference: str,
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    edges: Mapping[frozenset[str], EdgeEstimate],
) -> str | None:
    """The booth reference if in this row, else the row's first camera with a usable edge in the row.

    A row where no pair is usable falls back to its first camera with observations, so a
    one-camera row can still be linked to the others.
    """
    if reference in row:
        return reference if observations_by_camera.get(reference) else None
    for serial in row:
        if any(_usable(edges, serial, other) for other in row if other != serial):
            return serial
    return next((serial for serial in row if observations_by_camera.get(serial)), None)


def _lowest_error_paths(
    row: Sequence[str], source: str, edges: Mapping[frozenset[str], EdgeEstimate]
) -> tuple[np.ndarray, np.ndarray]:
    """Dijkstra over the row's usable edges weighted by error: distances and predecessors (len(row),)."""
    weights = np.zeros((len(row), len(row)))
    for (i, a), (j, b) in itertools.combinations(enumerate(row), 2):
        edge = _usable(edges, a, b)
        if edge is not None:
            weights[i, j] = weights[j, i] = max(edge.error, EDGE_WEIGHT_FLOOR)
    distances, predecessors = dijkstra(weights, indices=row.index(source), return_predecessors=True)
    return distances, predecessors


def _unreached_reason(
    serial: str, row_number: int, row: Sequence[str], reference: str, edges: Mapping[frozenset[str], EdgeEstimate]
) -> str:
    candidates = [edges[key] for other in row if other != serial and (key := frozenset((serial, other))) in edges]
    if not candidates:
        return f"shares no cube position with any other camera of row {row_number}"
    closest = max(candidates, key=lambda edge: len(edge.shared))
    other = closest.b if closest.a == serial else closest.a
    detail = closest.reason or "usable, but not connected to the row reference"
    return f"no chain of consistent positions to row {row_number} reference {reference} (with {other}: {detail})"


def calibrate_row(
    row: Sequence[str],
    row_number: int,
    reference: str,
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    edges: Mapping[frozenset[str], EdgeEstimate],
) -> RowSolution:
    """Intra-row stage: every camera of ``row`` in the frame of the row reference (the identity)."""
    reasons = {s: "no valid observation" for s in row if not observations_by_camera.get(s)}
    row_reference = _row_reference(row, reference, observations_by_camera, edges)
    if row_reference is None:
        return RowSolution(None, {}, (), reasons)
    placed = {row_reference: np.eye(4)}
    links = []
    distances, predecessors = _lowest_error_paths(row, row_reference, edges)
    for j, serial in enumerate(row):
        if serial in placed or serial in reasons:
            continue
        direct = _usable(edges, row_reference, serial)
        if direct is not None:
            placed[serial] = direct.transform(row_reference, serial)
            links.append(direct.link("intra_row", row_reference, serial))
        elif np.isfinite(distances[j]):
            path = [j]
            while path[-1] != row.index(row_reference):
                path.append(int(predecessors[path[-1]]))
            transform = np.eye(4)
            for parent, child in itertools.pairwise(reversed(path)):
                edge = edges[frozenset((row[parent], row[child]))]
                transform = transform @ edge.transform(row[parent], row[child])
                links.append(edge.link("intra_row", row[parent], row[child]))
            placed[serial] = transform
        else:
            reasons[serial] = _unreached_reason(serial, row_number, row, row_reference, edges)
    return RowSolution(row_reference, placed, tuple(_unique_links(links)), reasons)


def _unique_links(links: Iterable[GraphLink]) -> list[GraphLink]:
    seen: set[tuple[str, str]] = set()
    unique = []
    for link in links:
        if (link.parent, link.child) not in seen:
            seen.add((link.parent, link.child))
            unique.append(link)
    return unique


def _best_pair(
    placed_row: RowSolution, new_row: RowSolution, edges: Mapping[frozenset[str], EdgeEstimate]
) -> tuple[str, str, EdgeEstimate] | None:
    """The lowest-error usable edge between a placed row's and a new row's calibrated cameras."""
    candidates = [
        (edge.error, parent, child, edge)
        for parent in placed_row.reference_from_camera
        for child in new_row.reference_from_camera
        if (edge := _usable(edges, parent, child)) is not None
    ]
    if not candidates:
        return None
    _, parent, child, edge = min(candidates, key=lambda candidate: candidate[0])
    return parent, child, edge


def link_rows(
    solutions: Sequence[RowSolution], reference_row: int, edges: Mapping[frozenset[str], EdgeEstimate]
) -> tuple[dict[int, np.ndarray], list[GraphLink]]:
    """Inter-row stage: ``reference_from_row_reference`` per linked row index, and the links used.

    Rows are taken outwards from the reference's row; each is tied to its neighbour towards the
    reference (the paper's chain), or, when that pair of rows shares nothing usable, to whichever
    placed row gives the lowest-error pair.
    """
    placed = {reference_row: np.eye(4)}
    links = []
    pending = sorted((i for i in range(len(solutions)) if i != reference_row), key=lambda i: abs(i - reference_row))
    progress = True
    while pending and progress:
        progress = False
        for i in list(pending):
            neighbour = i + 1 if i < reference_row else i - 1
            options = [neighbour] + [r for r in placed if r != neighbour]
            for r in (r for r in options if r in placed):
                pair = _best_pair(solutions[r], solutions[i], edges)
                if pair is None:
                    continue
                parent, child, edge = pair
                placed[i] = (
                    placed[r]
                    @ solutions[r].reference_from_camera[parent]
                    @ edge.transform(parent, child)
                    @ invert_transform(solutions[i].reference_from_camera[child])
                )
                links.append(edge.link("inter_row", parent, child))
                pending.remove(i)
                progress = True
                break
    return placed, links


def _check_inputs(
    rows: Sequence[Sequence[str]], reference: str | None, depth_scale: Mapping[str, float] | None
) -> tuple[tuple[tuple[str, ...], ...], str]:
    layout = tuple(tuple(row) for row in rows)
    if not layout or any(not row for row in layout):
        raise CalibrationError("rows must be a non-empty list of non-empty camera lists")
    serials = [serial for row in layout for serial in row]
    if len(set(serials)) != len(serials):
        twice = sorted({serial for serial in serials if serials.count(serial) > 1})
        raise CalibrationError(f"a camera appears twice in rows: {twice}")
    booth_reference = reference if reference is not None else layout[0][0]
    if booth_reference not in serials:
        raise CalibrationError(f"reference camera {booth_reference} is not in any row")
    for serial, scale in (depth_scale or {}).items():
        if serial not in serials:
            raise CalibrationError(f"depth_scale names camera {serial}, which is not in any row")
        if not np.isfinite(scale) or scale <= 0:
            raise CalibrationError(f"depth_scale of camera {serial} must be finite and > 0, got {scale}")
    return layout, booth_reference


def complete_views(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
) -> dict[str, dict[str, CubeObservation]]:
    """The same mapping (serial -> position -> observation) with only the three-face observations."""
    return {s: {p: o for p, o in views.items() if o.complete} for s, views in observations_by_camera.items()}


def sort_observations(
    observations: Iterable[CubeObservation], serials: Iterable[str]
) -> tuple[dict[str, dict[str, CubeObservation]], list[RejectedObservation]]:
    """Valid observations as serial -> position -> observation, and those rejected with a reason."""
    by_camera: dict[str, dict[str, CubeObservation]] = {serial: {} for serial in serials}
    rejected = []
    for observation in observations:
        reason = None
        if observation.serial not in by_camera:
            reason = "camera is not in any row of booth.toml"
        elif observation.position in by_camera[observation.serial]:
            reason = "duplicate observation of this camera and position (kept the first)"
        elif not np.isfinite(observation.edge_m) or observation.edge_m <= 0:
            reason = f"cube edge must be > 0, got {observation.edge_m}"
        else:
            try:
                check_transform(observation.camera_from_cube, "camera_from_cube")
            except CalibrationError as error:
                reason = str(error)
        if reason is None:
            by_camera[observation.serial][observation.position] = observation
        else:
            rejected.append(RejectedObservation(observation.serial, observation.position, reason))
    return by_camera, rejected


def find_outliers(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    edges: Mapping[frozenset[str], EdgeEstimate],
) -> list[OutlierObservation]:
    """Observations that RANSAC dropped from most of their camera's usable edges at that position.

    A bad observation is dropped from every edge of its camera at that position, while the other
    cameras there keep it in all their other edges; so the vote attributes each dropped position to
    the observation at fault. With only two cameras at a position both are reported.
    """
    outliers = []
    for serial, by_position in observations_by_camera.items():
        for position in by_position:
            votes = []
            for edge in edges.values():
                if edge.usable and serial in (edge.a, edge.b) and position in edge.shared:
                    k = edge.shared.index(position)
                    votes.append((position not in edge.inliers, edge.distances_m[k], edge.angles_rad[k]))
            dropped = [vote for vote in votes if vote[0]]
            if votes and len(dropped) > len(votes) - len(dropped):
                distance_mm = float(np.median([d for _, d, _ in dropped]) * M_TO_MM)
                angle_deg = float(np.degrees(np.median([a for _, _, a in dropped])))
                reason = (
                    f"RANSAC dropped it from {len(dropped)} of {len(votes)} camera pairs at this position "
                    f"(median disagreement {distance_mm:.1f} mm / {angle_deg:.2f} deg)"
                )
                outliers.append(OutlierObservation(serial, position, reason, distance_mm, angle_deg))
    return outliers


def _cube_pose(reconstruction: PositionReconstruction) -> CubePose:
    """The mean of the position's complete views where it has any (a partial view's centre along
    its edge comes from the outline), else of its two-face views."""
    complete = np.array([o.complete for o in reconstruction.observations])
    view = reconstruction.select(complete) if complete.any() else reconstruction
    rotation = Rotation.from_matrix(view.reference_from_cube[:, :3, :3]).mean().as_matrix()
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = view.reference_from_cube[:, :3, 3].mean(axis=0)
    return CubePose(reconstruction.position, pose, view.serials)


def known_cube_poses(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    transforms: Mapping[str, np.ndarray],
    order: Sequence[str],
    excluded: Collection[tuple[str, str]] = (),
) -> dict[str, tuple[np.ndarray, float]]:
    """Per position, the cube pose ``T_reference_from_cube`` (4, 4) that the placed cameras
    (``transforms``) fix, and its edge in metres: the chordal mean of their observations with a
    known pose (complete ones only where there are any), labelled as the first in ``order``.
    ``excluded``: ``(serial, position)`` pairs to leave out (outliers)."""
    by_position: dict[str, list[CubeObservation]] = {}
    for serial in order:
        if serial not in transforms:
            continue
        for position, observation in observations_by_camera.get(serial, {}).items():
            if observation.pose_known and (serial, position) not in excluded:
                by_position.setdefault(position, []).append(observation)
    poses = {}
    for position, group in by_position.items():
        group = [o for o in group if o.complete] or group
        placed = np.array([transforms[o.serial] @ o.camera_from_cube for o in group])
        labelled = placed @ symmetry_transforms()[resolve_labelling(placed)]
        poses[position] = (mean_pose(labelled), float(np.median([o.edge_m for o in group])))
    return poses


def _place_on_cubes(
    reference: str,
    serial: str,
    observations: Mapping[str, CubeObservation],
    cubes: Mapping[str, tuple[np.ndarray, float]],
    params: GraphParams,
    rng: np.random.Generator,
) -> EdgeEstimate:
    """``T_reference_from_camera`` of one camera from the cube poses the placed cameras fix (an
    edge from the reference frame to the camera, RANSAC over the shared positions as for a pair)."""
    own = {p: o for p, o in observations.items() if o.pose_known and p in cubes}
    shared = tuple(sorted(own))
    if len(shared) < params.min_inliers:
        seen = sum(o.pose_known for o in observations.values())
        reason = (
            f"only {len(shared)} of its {seen} positions seen with two or three faces had the cube placed by "
            f"calibrated cameras (need {params.min_inliers})"
        )
        return EdgeEstimate(reference, serial, shared, (), reason=reason)
    reference_from_cubes = np.array([cubes[p][0] for p in shared])
    camera_from_cubes, edges_m = _stack([own[p] for p in shared])
    return estimate_from_poses(
        reference, serial, shared, reference_from_cubes, camera_from_cubes, edges_m, params, True, rng
    )


def place_through_cube_poses(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    transforms: Mapping[str, np.ndarray],
    order: Sequence[str],
    params: GraphParams,
    excluded: Collection[tuple[str, str]] = (),
) -> tuple[dict[str, np.ndarray], dict[str, EdgeEstimate]]:
    """Place the cameras the row chains left out on the cube poses the placed cameras fix.

    ``transforms``: ``T_reference_from_camera`` (4, 4) of the cameras placed so far (the
    reference ``order[0]`` among them); every other camera of ``order`` with observations is
    placed, like one end of a camera pair, on the positions where its cube (two or three faces)
    and the placed cameras' cube are both known: so through any calibrated camera of any row. Each
    round recomputes the cube poses with the cameras placed in the last, until no more can be
    placed. Returns all transforms, and the estimate of each camera tried (its ``reason`` says why
    an unusable one failed; a usable one's ``outliers`` are positions RANSAC dropped).
    """
    placed = dict(transforms)
    estimates: dict[str, EdgeEstimate] = {}
    rng = np.random.default_rng(params.seed)
    pending = [s for s in order if s not in placed and observations_by_camera.get(s)]
    while pending:
        cubes = known_cube_poses(observations_by_camera, placed, order, excluded)
        for serial in pending:
            estimates[serial] = _place_on_cubes(order[0], serial, observations_by_camera[serial], cubes, params, rng)
        newly = [serial for serial in pending if estimates[serial].usable]
        if not newly:
            break
        for serial in newly:
            placed[serial] = estimates[serial].transform(order[0], serial)
        pending = [serial for serial in pending if serial not in newly]
    return placed, estimates


def partial_outliers(
    observations_by_camera: Mapping[str, Mapping[str, CubeObservation]],
    transforms: Mapping[str, np.ndarray],
    order: Sequence[str],
    params: GraphParams,
    excluded: Collection[tuple[str, str]] = (),
) -> list[OutlierObservation]:
    """Partial observations of placed cameras that disagree, by more than the inter-row
    thresholds, with the cube the other placed cameras fix at their position: their complete
    views, or where there are none at least ``MIN_PARTIAL_WITNESSES`` two-face views.

    A two-face view is compared as a pose (cube centre, rotation); a one-face view (or a two-face
    one with a cut outline) by its planes: the angle of each normal to the nearest model face and
    its offset from that face's plane. A green patch that is not the cube (a towel, a box) seen as
    one face lands far from every face.
    """
    distance_limit_m, angle_limit_rad = params.thresholds(inter_row=True)
    outliers = []
    for serial in order:
        if serial not in transforms:
            continue
        for position, observation in observations_by_camera.get(serial, {}).items():
            if observation.complete or (serial, position) in excluded:
                continue
            witnesses = {s: {position: by_position[position]} for s, by_position in observations_by_camera.items()
                         if s != serial and position in by_position and (s, position) not in excluded}
            complete = complete_views(witnesses)
            if not any(complete.values()):
                if sum(o.pose_known for views in witnesses.values() for o in views.values()) < MIN_PARTIAL_WITNESSES:
                    continue
                complete = witnesses
            cubes = known_cube_poses(complete, transforms, order)
            if position not in cubes:
                continue
            distance_m, angle_rad = _disagreement(observation, transforms[serial], *cubes[position])
            if distance_m > distance_limit_m or angle_rad > angle_limit_rad:
                reason = (
                    f"its {len(observation.faces)}-face view disagrees with the cube the other cameras fix here "
                    f"({distance_m * M_TO_MM:.1f} mm / {np.degrees(angle_rad):.2f} deg)"
                )
                outliers.append(
                    OutlierObservation(serial, position, reason, distance_m * M_TO_MM, float(np.degrees(angle_rad)))
                )
    return outliers


def _disagreement(
    observation: CubeObservation, reference_from_camera: np.ndarray, cube: np.ndarray, edge_m: float
) -> tuple[float, float]:
    """Distance (m) and angle (rad) of a partial observation to a known cube pose (4, 4)."""
    if observation.pose_known:
        pose = observation.camera_from_cube[None]
        _, distances, angles = score_relative_pose(reference_from_camera, cube[None], pose)
        return float(distances[0]), float(angles[0])
    centres, normals = model_faces(cube[None], edge_m)
    distance, angle = 0.0, 0.0
    for face in observation.faces:
        normal = reference_from_camera[:3, :3] @ face.normal
        centroid = reference_from_camera[:3, :3] @ face.centroid + reference_from_camera[:3, 3]
        nearest = int(np.argmax(normals[0] @ normal))
        angle = max(angle, float(np.arccos(np.clip(normals[0, nearest] @ normal, -1.0, 1.0))))
        distance = max(distance, abs(float(normals[0, nearest] @ (centroid - centres[0, nearest]))))
    return distance, angle


def _unlinked_row_reason(
    row_index: int,
    solutions: Sequence[RowSolution],
    row_placement: Mapping[int, np.ndarray],
    edges: Mapping[frozenset[str], EdgeEstimate],
) -> str:
    linked = ", ".join(str(r + 1) for r in sorted(row_placement))
    reason = f"row {row_index + 1} shares no consistent cube positions with placed rows {linked}"
    candidates = [
        edge
        for r in row_placement
        for parent in solutions[r].reference_from_camera
        for child in solutions[row_index].reference_from_camera
        if (edge := edges.get(frozenset((parent, child)))) is not None
    ]
    if not candidates:
        return f"{reason} (no camera pair between them saw the cube at the same position)"
    closest = max(candidates, key=lambda edge: len(edge.shared))
    return f"{reason} (closest pair {closest.a}-{closest.b}: {closest.reason})"


def _solve(
    layout: tuple[tuple[str, ...], ...],
    booth_reference: str,
    by_camera: Mapping[str, Mapping[str, CubeObservation]],
    edges: Mapping[frozenset[str], EdgeEstimate],
) -> tuple[dict[str, np.ndarray], dict[str, str], list[GraphLink], list[str | None]]:
    """Intra-row then inter-row: transforms, reasons for the rest, links and row references."""
    reference_row = next(i for i, row in enumerate(layout) if booth_reference in row)
    solutions = [calibrate_row(row, i + 1, booth_reference, by_camera, edges) for i, row in enumerate(layout)]
    reasons = {serial: reason for solution in solutions for serial, reason in solution.reasons.items()}
    if solutions[reference_row].reference is None:
        # Nothing can be expressed in the frame of a camera that saw nothing.
        blocked = f"the reference camera {booth_reference} has no valid observation"
        reasons = {serial: blocked for row in layout for serial in row} | {booth_reference: "no valid observation"}
        return {}, reasons, [], [solution.reference for solution in solutions]
    row_placement, inter_links = link_rows(solutions, reference_row, edges)
    transforms = {}
    for i, solution in enumerate(solutions):
        if i not in row_placement:
            reason = _unlinked_row_reason(i, solutions, row_placement, edges)
            for serial in solution.reference_from_camera:
                reasons[serial] = reason
            continue
        for serial, pose in solution.reference_from_camera.items():
            transforms[serial] = row_placement[i] @ pose
    links = [link for solution in solutions for link in solution.links] + inter_links
    return transforms, reasons, links, [solution.reference for solution in solutions]


def _explain(reason: str, serial: str, rejected: Sequence[RejectedObservation]) -> str:
    """Say why a camera had no valid observation: its rejections, most common reason first."""
    if "no valid observation" not in reason:
        return reason
    own = Counter(r.reason for r in rejected if r.serial == serial)
    if not own:
        return f"{reason}: it recorded no position"
    summary = "; ".join(f"{text} ({count}x)" for text, count in own.most_common(MAX_REASONS_SHOWN))
    return f"{reason}: all {sum(own.values())} of its observations were rejected: {summary}"


def calibrate_paper(
    observations: Sequence[CubeObservation],
    rows: Sequence[Sequence[str]],
    reference: str | None = None,
    depth_scale: Mapping[str, float] | None = None,
    params: GraphParams = GraphParams(),  # frozen, so one shared default is safe
    rejected: Sequence[RejectedObservation] = (),
) -> CalibrationResult:
    """Calibrate a booth with the paper's graph method.

    ``observations``: cube fits, any cameras and positions (camera frames, metres). ``rows``: camera
    serials per row, top row first. ``reference``: the booth reference camera (default: first of
    the first row). ``depth_scale``: booth.toml's per-camera factors, reported only (extraction
    applies them). ``rejected``: extraction's rejections, carried into the result.

    Raises ``CalibrationError`` only for programmer errors (empty rows, unknown reference, bad
    params); bad or insufficient data ends up in ``uncalibrated``, ``rejected`` or ``outliers``.
    """
    layout, booth_reference = _check_inputs(rows, reference, depth_scale)
    order = [booth_reference, *(serial for row in layout for serial in row if serial != booth_reference)]
    by_camera, own_rejections = sort_observations(observations, order)
    # The paper's row chains on complete views, then every camera they left out on the cube poses.
    complete = complete_views(by_camera)
    edges = build_edges(complete, layout, params)
    transforms, reasons, links, row_references = _solve(layout, booth_reference, complete, edges)
    outliers = [o for o in find_outliers(complete, edges) if o.serial in transforms]
    if not transforms and any(o.pose_known for o in by_camera[booth_reference].values()):
        transforms = {booth_reference: np.eye(4)}
        reasons = {s: f"the reference camera {booth_reference} saw no position with three faces" for s in order[1:]}
    transforms, placements = place_through_cube_poses(
        by_camera, transforms, order, params, {(o.serial, o.position) for o in outliers}
    )
    for serial, placement in placements.items():
        if placement.usable:
            links.append(placement.link(CUBE_POSES_STAGE, booth_reference, serial))
            reasons.pop(serial, None)
            outliers.extend(_placement_outliers(placement))
        else:
            earlier = reasons.get(serial, "not reached by the calibration graph")
            reasons[serial] = f"{earlier}; nor on the cube poses of the calibrated cameras: {placement.reason}"
    outliers.extend(partial_outliers(by_camera, transforms, order, params, {(o.serial, o.position) for o in outliers}))
    excluded = {(o.serial, o.position) for o in outliers}
    valid = [o for by_position in by_camera.values() for o in by_position.values()]
    reconstructions = reconstruct_positions([o for o in valid if o.pose_known], transforms, order)
    inlier_views = [r.select(np.array([(s, r.position) not in excluded for s in r.serials])) for r in reconstructions]
    cube_poses = tuple(_cube_pose(view) for view in inlier_views if view.serials)
    return CalibrationResult(
        method=METHOD,
        reference_camera=booth_reference,
        cameras=tuple(_cameras(layout, transforms, inlier_views, depth_scale or {})),
        uncalibrated=tuple(
            UncalibratedCamera(
                serial,
                i + 1,
                j + 1,
                _explain(reasons.get(serial, "not reached by the calibration graph"), serial, rejected),
            )
            for i, row in enumerate(layout)
            for j, serial in enumerate(row)
            if serial not in transforms
        ),
        rejected=(*rejected, *own_rejections),
        outliers=tuple(outliers),
        metrics=table1_from_reconstructions(inlier_views, layout),
        links=tuple(links),
        row_references=tuple(row_references),
        symmetries=(
            *(
                ResolvedSymmetry(serial, r.position, int(index))
                for r in reconstructions
                for serial, index in zip(r.serials, r.symmetries, strict=True)
            ),
            *_face_symmetries([o for o in valid if not o.pose_known], transforms, cube_poses),
        ),
        cube_poses=cube_poses,
        positions=tuple(sorted({o.position for o in valid})),
        edge_m=float(np.median([o.edge_m for o in valid])) if valid else CUBE_EDGE_M,
    )


def _placement_outliers(placement: EdgeEstimate) -> list[OutlierObservation]:
    """The positions RANSAC dropped while placing a camera on the cube poses."""
    outliers = []
    for position in placement.outliers:
        k = placement.shared.index(position)
        distance_mm, angle_deg = float(placement.distances_m[k] * M_TO_MM), float(np.degrees(placement.angles_rad[k]))
        reason = (
            f"placing the camera on the calibrated cameras' cube poses, RANSAC dropped it "
            f"(disagreement {distance_mm:.1f} mm / {angle_deg:.2f} deg)"
        )
        outliers.append(OutlierObservation(placement.b, position, reason, distance_mm, angle_deg))
    return outliers


def _face_symmetries(
    observations: Sequence[CubeObservation], transforms: Mapping[str, np.ndarray], cube_poses: Sequence[CubePose]
) -> list[ResolvedSymmetry]:
    """Symmetries of the observations whose pose is known only through their planes (one face, or
    two with a cut outline), resolved against the cube pose of their position."""
    cubes = {pose.position: pose.T_reference_from_cube for pose in cube_poses}
    usable = [o for o in observations if o.serial in transforms and o.position in cubes]
    symmetries = []
    for o in usable:
        index = resolve_against(cubes[o.position], (transforms[o.serial] @ o.camera_from_cube)[None])[0]
        symmetries.append(ResolvedSymmetry(o.serial, o.position, int(index)))
    return symmetries


def _cameras(
    layout: tuple[tuple[str, ...], ...],
    transforms: Mapping[str, np.ndarray],
    views: Sequence[PositionReconstruction],
    depth_scale: Mapping[str, float],
) -> list[CameraCalibration]:
    cameras = []
    for i, row in enumerate(layout):
        for j, serial in enumerate(row):
            if serial not in transforms:
                continue
            residual_mm, residual_deg = camera_residuals(serial, views)
            # A position counts when someone else saw it too: only then did it take part in an edge.
            positions = tuple(view.position for view in views if serial in view.serials and len(view.serials) > 1)
            cameras.append(
                CameraCalibration(
                    serial=serial,
                    row=i + 1,
                    col=j + 1,
                    T_reference_from_camera=transforms[serial],
                    depth_scale=float(depth_scale.get(serial, 1.0)),
                    residual_mm=residual_mm,
                    residual_deg=residual_deg,
                    observations=len(positions),
                    positions=positions,
                )
            )
    return cameras

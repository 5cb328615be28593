"""The global method: one sparse least squares over every camera pose, cube pose and depth model.

Starting from the graph solution (its resolved symmetries and cube poses put every observation in
one labelling per position), every camera's ``T_reference_from_camera`` (the reference camera's
fixed at identity), every position's ``T_reference_from_cube`` and every camera's depth correction
(a scale, and a smooth field where the data constrain it, see ``calibration.depth_model``) are
solved together. Each residual is one (subsampled) face point's distance to its face plane of the
known cube model; point ``p`` of camera ``c`` at position ``k``::

    q = p * s_c * (1 + field_c(u, v))                       corrected point, camera frame
    r = n_k . (R_c q + t_c - t_k) - edge / 2                n_k = R_k n: face normal, reference frame
    rho = r / (s_c * (1 + field_c(u, v)))                   in the sensor's own units

Dividing by the correction is the maximum-likelihood weighting for noise that lives in the sensor's
units; measured in the corrected frame, shrinking every camera's points would shrink the noise too
and the solver would lower every scale (DESIGN.md section 6). The known edge fixes every scale,
the reference camera's included, and the cube's right angles seen from several positions and by
several cameras fix the field's tilt, which would otherwise pass for a camera rotation. The field's
coefficients have a Tikhonov prior so that where the cube never was the field stays near zero.

The booth's floor and walls are planar and fill most of every image (``calibration.scene_planes``).
Every camera's planes are brought into the reference frame with the starting poses and grouped into
physical planes; each plane seen by two or more cameras with a depth field becomes an unknown (unit normal ``n_j``, two
tangent parameters, and offset ``d_j``), and a subsample of each camera's inlier points of it adds::

    rho = w_cj * (n_j . (R_c q + t_c) - d_j) / (s_c * (1 + field_c(u, v)))

with ``q`` the corrected point as above and ``w_cj = point_sigma / sigma(z)`` at the point's depth
``z``: stereo depth noise grows as ``z^2``, scaled to the scatter of that camera's points of the
plane (the far walls' points are noisier than the cube's). These tie the cameras' depth fields
and scales together across the whole image, where the cube never was.
Nothing is chained row to row. Observations still far off after the solve are dropped and the
problem is solved once more.

The default method (:func:`refine_global`) solves with rigid poses and scales first, then with the
depth fields, checks both on held-out positions (``calibration.uncertainty``) and keeps each
camera's field only where its held-out error improves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from itertools import pairwise

import numpy as np
from scipy.linalg import null_space
from scipy.optimize import OptimizeResult, least_squares
from scipy.sparse import coo_matrix, csr_matrix, identity

from calibration.camera_model import Intrinsics
from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import (
    DEFAULT_FIELD_ORDER,
    DepthCorrection,
    correct_observations,
    exp_so3,
    field_basis,
    field_terms,
    normalised_pixels,
)
from calibration.errors import CalibrationError
from calibration.metrics import (
    M_TO_MM,
    camera_residuals,
    reconstruct_positions,
    table1_from_reconstructions,
)
from calibration.observation import CubeObservation
from calibration.result import (
    CalibrationResult,
    CubePose,
    OutlierObservation,
    RejectedPlane,
    SharedPlane,
    UncalibratedCamera,
)
from calibration.scene_planes import PLANE_POINTS_MIN, fit_plane, pixel_uv, screen_planes
from calibration.stopwatch import Stopwatch
from calibration.transforms import apply_transform, make_transform
from calibration.uncertainty import (
    FoldModel,
    HeldOutError,
    PoseUncertainty,
    holdout_check,
    holdout_folds,
    pose_uncertainty,
    verdict,
)

METHOD = "global"
OUTLIER_PREFIX = "global solve"  # how the reasons of the observations this method drops begin
POSE_PARAMS = 6  # rotation vector (rad) then translation (m)
CAMERA_FIXED = 7  # a camera block's entries before its field: rotation (3), translation (3), scale (1)
SCALE_ENTRY = 6  # index of the scale within a camera block
PLANE_PARAMS = 3  # a shared plane's unknowns: two tangent turns of its normal (rad), then its offset (m)
PLANE_TANGENTS = 2
SMALL_ANGLE_RAD = 1e-8  # below this the series of the SO(3) left Jacobian is exact to double precision
# Relative ridge on a block's Gram matrix before whitening: keeps the Cholesky factor defined for a
# block the data barely constrain, far below any information the data carry.
GRAM_REGULARISATION = 1e-12
SOLVER_TOLERANCE = 1e-9  # ftol / xtol / gtol: relative changes far below the noise (1e-10 only adds rejected steps)
# scipy's iterative inner solver (LSMR, the finite-difference check's) must solve each Gauss-Newton
# step accurately: with its default tolerance the steps are poor and the outer iterations run into the hundreds.
LSMR_TOLERANCE = 1e-10
TRUST_REGION_ITERATIONS = 10  # root-finding steps for the Levenberg-Marquardt parameter of a bounded step
TRUST_REGION_RTOL = 0.01  # a bounded step's length may miss the trust region's radius by this fraction
EPS = np.finfo(np.float64).eps


def _huber(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scipy's huber loss: quadratic in the residual up to the scale, linear beyond."""
    small = z <= 1
    root = np.sqrt(np.maximum(z, 1.0))  # the quadratic branch never divides
    return np.where(small, z, 2 * root - 1), np.where(small, 1.0, 1 / root), np.where(small, 0.0, -0.5 / root**3)


# rho(z) and its first two derivatives of the squared scaled residual z: scipy's least_squares losses.
LOSSES: dict[str, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
    "linear": lambda z: (z, np.ones_like(z), np.zeros_like(z)),
    "soft_l1": lambda z: (2 * (np.sqrt(1 + z) - 1), (1 + z) ** -0.5, -0.5 * (1 + z) ** -1.5),
    "huber": _huber,
    "cauchy": lambda z: (np.log1p(z), 1 / (1 + z), -1 / (1 + z) ** 2),
    "arctan": lambda z: (np.arctan(z), 1 / (1 + z**2), -2 * z / (1 + z**2) ** 2),
}


@dataclass(frozen=True, slots=True)
class RefinementParams:
    """Settings of the global refinement; metres unless named otherwise.

    ``depth_self_calibration``: estimate a smooth depth field per camera besides its scale (off:
    rigid poses and one scale per camera). ``field_order``: highest cosine order of the field;
    ``field_prior_rms``: the Tikhonov prior's standard deviation of each field coefficient
    (relative depth); ``min_field_observations``: a camera's field is only free with this many
    observations. ``max_points_per_face`` face points per face enter the solve (seeded subsample),
    ``holdout_points_per_face`` in the held-out check's solves.
    ``robust_loss`` / ``robust_scale_m``: scipy's loss and its scale (quadratic below it);
    ``point_sigma_m`` is the noise of one point residual, which weighs the prior against the data.
    An observation whose RMS residual exceeds ``outlier_factor`` times the median and
    ``outlier_floor_m`` is dropped before the second solve. ``holdout_folds``: folds over positions
    of the held-out check (0: no check, every eligible field is kept); a camera keeps its field
    only where its held-out error with the field is below its error without, plus
    ``field_tolerance_mm``. ``max_evaluations`` caps each solve. ``scene_planes``: add the floor
    and walls the observations carry as shared planes for the cameras with a depth field (see the
    module docstring; the rigid model, ``depth_self_calibration=False``, uses none), with up to
    ``max_points_per_plane`` points per camera and plane (seeded subsample over its observations;
    the held-out check's solves take the same share of them as of the face points).
    """

    depth_self_calibration: bool = True
    field_order: int = DEFAULT_FIELD_ORDER
    field_prior_rms: float = 0.002  # twice the ~0.1 % RMS of D4xx non-flatness: the prior barely pulls
    min_field_observations: int = 4  # two per cube band is the least that pins a tilt in each band
    max_points_per_face: int = 300
    holdout_points_per_face: int = 100  # the held-out check compares models: fewer points suffice
    robust_loss: str = "soft_l1"
    robust_scale_m: float = 0.003  # ~1.5 x the D4xx depth noise at the cube's distance
    point_sigma_m: float = 0.002  # ~ D4xx depth noise at 1-1.5 m
    # Good observations' RMS residuals spread to about twice their median (0.6-1 mm on the virtual
    # booth's sets, worst 1.2-2.1 mm).
    outlier_factor: float = 3.0
    outlier_floor_m: float = 0.0025
    max_evaluations: int = 30  # warm-started solves converge in 3-10
    holdout_folds: int = 4
    field_tolerance_mm: float = 0.0
    scene_planes: bool = True
    # Per camera and plane, pooled over its observations. On the virtual booth's sets (7 measured)
    # 1600 lowered the worst camera's error against the truth in every one; 400 helped in about
    # half, 3200 less than 1600: the planes' own small errors (flying pixels, corners) begin to count.
    max_points_per_plane: int = 1600
    seed: int = 0

    def __post_init__(self) -> None:
        if self.robust_loss not in LOSSES:
            raise CalibrationError(f"RefinementParams.robust_loss={self.robust_loss!r} is not one of {tuple(LOSSES)}")
        for name in ("field_prior_rms", "robust_scale_m", "point_sigma_m", "outlier_factor", "outlier_floor_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"RefinementParams.{name} must be finite and > 0, got {value}")
        if (
            min(self.max_points_per_face, self.holdout_points_per_face, self.max_points_per_plane) < 3
            or self.max_evaluations < 1
            or (self.holdout_folds < 0)
        ):
            raise CalibrationError(
                "RefinementParams needs max_points_per_face >= 3, max_points_per_plane >= 3, max_evaluations >= 1 "
                "and holdout_folds >= 0"
            )
        if self.holdout_folds == 1:
            raise CalibrationError("RefinementParams.holdout_folds must be 0 (off) or >= 2")
        field_terms(self.field_order)  # validates the order


@dataclass(frozen=True, slots=True, eq=False)
class CameraState:
    """A camera's estimate: ``T_reference_from_camera`` (4, 4) and its depth correction."""

    T_reference_from_camera: np.ndarray
    correction: DepthCorrection


@dataclass(frozen=True, slots=True, eq=False)
class Runs:
    """Runs of consecutive rows that meet the same parameter blocks: one camera, and one position
    (face point rows) or one shared plane (plane point rows).

    Run ``i`` holds rows ``bounds[i]:bounds[i + 1]`` (``bounds`` (R + 1,)) of camera ``camera[i]``
    and position or plane ``other[i]`` (R,). Within a run every rotation, left Jacobian and
    whitening block is the same, so each applies as one matrix product per run, not a gather per
    row; :func:`build_problem` keeps each observation's points, and each camera's points of one
    plane, together, so there are about as many runs as observations.
    """

    bounds: np.ndarray
    camera: np.ndarray
    other: np.ndarray

    def slices(self) -> list[slice]:
        """The rows of every run."""
        return [slice(start, stop) for start, stop in pairwise(self.bounds.tolist())]

    def __iter__(self) -> Iterator[tuple[slice, int, int]]:
        """The rows, camera and position or plane of every run."""
        return zip(self.slices(), self.camera.tolist(), self.other.tolist(), strict=True)

    def spread(self, values: np.ndarray) -> np.ndarray:
        """Per-run values (R, ...) repeated onto the runs' rows (N, ...)."""
        return np.repeat(values, np.diff(self.bounds), axis=0)


def find_runs(camera: np.ndarray, other: np.ndarray) -> Runs:
    """The :class:`Runs` of rows with camera ``camera`` (N,) and position or plane ``other`` (N,)."""
    change = (np.diff(camera) != 0) | (np.diff(other) != 0)
    starts = np.flatnonzero(np.concatenate([[len(camera) > 0], change]))
    return Runs(np.append(starts, len(camera)), camera[starts], other[starts])


@dataclass(frozen=True, slots=True, eq=False)
class Problem:
    """One least-squares problem, flattened for vectorised residuals.

    Cameras ``serials`` (index 0 is the booth reference, fixed) with their depth image sizes
    ``image_sizes`` ((width, height), (0, 0) without intrinsics); ``positions``; the used
    ``observations`` with their camera and position index ``obs_camera``, ``obs_position`` (O,).
    Per point (N,): ``points`` (N, 3) metres in the camera frame, ``normals`` (N, 3) its face's
    normal in the common cube labelling, ``half_edges`` (N,) metres, ``owner`` (N,) observation
    index, ``basis`` (N, K) the field's basis (zeros without intrinsics). ``field_free`` (C,) bool:
    whose field is solved. Starting values: ``camera_poses`` (C, 4, 4), ``cube_poses`` (P, 4, 4)
    ``T_reference_from_cube``, ``scales`` (C,), ``fields`` (C, K). ``prior_weight`` (metres) turns
    a field coefficient into its prior residual.

    Shared planes (S of them, seen by ``plane_serials``): starting ``plane_normals`` (S, 3) unit and
    ``plane_offsets`` (S,) metres in the reference frame, ``plane_tangents`` (S, 3, 2) the fixed
    directions the normal turns about. Per plane point (M,): ``plane_points`` (M, 3) metres in its
    camera's frame, ``plane_camera`` / ``plane_index`` (M,) its camera and plane, ``plane_weights``
    (M,) and ``plane_basis`` (M, K) the field's basis at its pixel. ``point_runs`` and
    ``plane_runs``: the point rows' and plane point rows' :class:`Runs`. ``rejected_planes``: the
    observations' planes left out by ``calibration.scene_planes.screen_planes``.
    """

    serials: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    positions: tuple[str, ...]
    observations: tuple[CubeObservation, ...]
    obs_camera: np.ndarray
    obs_position: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    half_edges: np.ndarray
    owner: np.ndarray
    basis: np.ndarray
    field_free: np.ndarray
    camera_poses: np.ndarray
    cube_poses: np.ndarray
    scales: np.ndarray
    fields: np.ndarray
    prior_weight: float
    field_order: int
    plane_serials: tuple[tuple[str, ...], ...]
    plane_normals: np.ndarray
    plane_offsets: np.ndarray
    plane_tangents: np.ndarray
    plane_points: np.ndarray
    plane_camera: np.ndarray
    plane_index: np.ndarray
    plane_weights: np.ndarray
    plane_basis: np.ndarray
    point_runs: Runs
    plane_runs: Runs
    rejected_planes: tuple[RejectedPlane, ...] = ()

    @property
    def point_camera(self) -> np.ndarray:
        """Camera index (N,) of every point."""
        return self.obs_camera[self.owner]

    @property
    def point_position(self) -> np.ndarray:
        """Position index (N,) of every point."""
        return self.obs_position[self.owner]

    @property
    def terms(self) -> int:
        """Number K of field terms per camera."""
        return self.basis.shape[1]


@dataclass(frozen=True, slots=True, eq=False)
class Layout:
    """Where each unknown sits in the parameter vector.

    A camera's block is contiguous: pose (6, not for the reference), scale (1), field (K, if free).
    ``camera_columns`` (C, 7 + K) gives the column of each of a camera's padded entries (rotation,
    translation, scale, field terms), -1 where not free; ``cube_columns`` (P, 6) likewise for the
    cube poses, which follow the cameras, and ``plane_columns`` (S, 3) for the shared planes last.
    """

    camera_columns: np.ndarray
    cube_columns: np.ndarray
    plane_columns: np.ndarray
    size: int

    @property
    def camera_valid(self) -> np.ndarray:
        """(C, 7 + K) bool: which padded camera entries are free."""
        return self.camera_columns >= 0


def make_layout(problem: Problem) -> Layout:
    """The parameter layout (see :class:`Layout`)."""
    valid = np.ones((len(problem.serials), CAMERA_FIXED + problem.terms), dtype=bool)
    valid[0, :POSE_PARAMS] = False  # the reference camera's frame is the reference frame
    valid[:, CAMERA_FIXED:] = problem.field_free[:, None]
    # A camera without observations (only ever the reference) has nothing to fix its scale.
    valid[:, SCALE_ENTRY] = np.bincount(problem.obs_camera, minlength=len(problem.serials)) > 0
    columns = np.where(valid, np.cumsum(valid).reshape(valid.shape) - 1, -1)
    start = int(valid.sum())
    cube_columns = start + np.arange(len(problem.positions) * POSE_PARAMS).reshape(-1, POSE_PARAMS)
    start += cube_columns.size
    plane_columns = start + np.arange(len(problem.plane_offsets) * PLANE_PARAMS).reshape(-1, PLANE_PARAMS)
    return Layout(columns, cube_columns, plane_columns, start + plane_columns.size)


def _padded_start(problem: Problem, layout: Layout) -> np.ndarray:
    padded = np.zeros(layout.camera_columns.shape)
    padded[:, SCALE_ENTRY] = problem.scales
    padded[:, CAMERA_FIXED:] = problem.fields
    return padded


def initial_vector(problem: Problem, layout: Layout) -> np.ndarray:
    """Start: zero pose perturbations, the starting scales and fields."""
    x = np.zeros(layout.size)
    x[layout.camera_columns[layout.camera_valid]] = _padded_start(problem, layout)[layout.camera_valid]
    return x


@dataclass(frozen=True, slots=True, eq=False)
class State:
    """What a parameter vector means: rotation vectors and rotations (C or P, 3 / 3x3), translations
    (metres), scales (C,) and fields (C, K); the shared planes' turns (S, 3) (rotation vectors of
    their normals), unit normals (S, 3) and offsets (S,) metres."""

    camera_rotvecs: np.ndarray
    camera_rotations: np.ndarray
    camera_translations: np.ndarray
    cube_rotvecs: np.ndarray
    cube_rotations: np.ndarray
    cube_translations: np.ndarray
    scales: np.ndarray
    fields: np.ndarray
    plane_rotvecs: np.ndarray
    plane_normals: np.ndarray
    plane_offsets: np.ndarray


def unpack(problem: Problem, layout: Layout, x: np.ndarray) -> State:
    """The state at ``x``; rotations are left perturbations ``exp(w) R0`` of the starting ones, and
    a plane's normal is its starting one turned by ``exp(T a)`` (``T`` its two tangents)."""
    padded = _padded_start(problem, layout)
    padded[:, :POSE_PARAMS] = 0.0
    padded[layout.camera_valid] = x[layout.camera_columns[layout.camera_valid]]
    cube = x[layout.cube_columns]
    plane = x[layout.plane_columns]
    plane_rotvecs = np.einsum("sij,sj->si", problem.plane_tangents, plane[:, :PLANE_TANGENTS])
    return State(
        camera_rotvecs=padded[:, :3],
        camera_rotations=exp_so3(padded[:, :3]) @ problem.camera_poses[:, :3, :3],
        camera_translations=problem.camera_poses[:, :3, 3] + padded[:, 3:POSE_PARAMS],
        cube_rotvecs=cube[:, :3],
        cube_rotations=exp_so3(cube[:, :3]) @ problem.cube_poses[:, :3, :3],
        cube_translations=problem.cube_poses[:, :3, 3] + cube[:, 3:],
        scales=padded[:, SCALE_ENTRY],
        fields=padded[:, CAMERA_FIXED:],
        plane_rotvecs=plane_rotvecs,
        plane_normals=np.einsum("sij,sj->si", exp_so3(plane_rotvecs), problem.plane_normals),
        plane_offsets=problem.plane_offsets + plane[:, PLANE_TANGENTS],
    )


@dataclass(frozen=True, slots=True, eq=False)
class _Terms:
    """Per-row values shared by the residuals and the Jacobian (face point or plane point rows)."""

    residuals: np.ndarray  # (N,) r, metres, corrected frame
    scales: np.ndarray  # (N,) s
    gains: np.ndarray  # (N,) 1 + field
    factors: np.ndarray  # (N,) s * (1 + field)
    rotated: np.ndarray  # (N, 3) R_c q
    normals: np.ndarray  # (N, 3) m = R_k n
    offsets: np.ndarray  # (N, 3) d = R_c q + t_c - t_k


def _by_run(values: np.ndarray, runs: Runs, matrices: np.ndarray) -> np.ndarray:
    """``values[rows] @ matrices[i]`` on the rows of every run ``i``: values (N, a), matrices (R, a, b)
    or (R, a); (N, b) or (N,). One product per run instead of a per-row gather of the matrices."""
    out = np.empty(values.shape[:1] + matrices.shape[2:])
    for rows, matrix in zip(runs.slices(), matrices, strict=True):
        np.matmul(values[rows], matrix, out=out[rows])
    return out


def _corrected_rotated(
    points: np.ndarray, basis: np.ndarray, runs: Runs, state: State
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scales ``s`` (N,), gains ``1 + field`` (N,), factors ``s * (1 + field)`` (N,) and ``R_c q``
    (N, 3), metres, of points (N, 3) in their camera's frame with the field's basis (N, K) at their
    pixels."""
    cameras = runs.camera
    scales = runs.spread(state.scales[cameras])
    gains = 1.0 + _by_run(basis, runs, state.fields[cameras])
    factors = scales * gains
    rotated = _by_run(points, runs, state.camera_rotations[cameras].transpose(0, 2, 1)) * factors[:, None]
    return scales, gains, factors, rotated


def _terms(problem: Problem, state: State) -> _Terms:
    runs = problem.point_runs
    scales, gains, factors, rotated = _corrected_rotated(problem.points, problem.basis, runs, state)
    shift = state.camera_translations[runs.camera] - state.cube_translations[runs.other]
    offsets = rotated + runs.spread(shift)
    normals = _by_run(problem.normals, runs, state.cube_rotations[runs.other].transpose(0, 2, 1))
    residuals = np.einsum("ni,ni->n", normals, offsets) - problem.half_edges
    return _Terms(residuals, scales, gains, factors, rotated, normals, offsets)


def _plane_terms(problem: Problem, state: State) -> _Terms:
    """The same per plane point: ``offsets`` holds ``R_c q + t_c`` (the point, reference frame), and
    residuals are unweighted (metres, corrected frame)."""
    runs = problem.plane_runs
    scales, gains, factors, rotated = _corrected_rotated(problem.plane_points, problem.plane_basis, runs, state)
    placed = rotated + runs.spread(state.camera_translations[runs.camera])
    normals = runs.spread(state.plane_normals[runs.other])
    residuals = np.einsum("ni,ni->n", normals, placed) - runs.spread(state.plane_offsets[runs.other])
    return _Terms(residuals, scales, gains, factors, rotated, normals, placed)


def _prior_entries(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Camera index and field term (F,) of each prior row."""
    cameras = np.flatnonzero(problem.field_free)
    return np.repeat(cameras, problem.terms), np.tile(np.arange(problem.terms), len(cameras))


@dataclass(frozen=True, slots=True, eq=False)
class _Evaluation:
    """The problem at one parameter vector: its ``state`` and the terms of its face point rows
    (``points``) and plane point rows (``planes``), which the residuals and the Jacobian share."""

    state: State
    points: _Terms
    planes: _Terms


def _evaluate(problem: Problem, layout: Layout, x: np.ndarray) -> _Evaluation:
    """The :class:`_Evaluation` at ``x``."""
    state = unpack(problem, layout, x)
    return _Evaluation(state, _terms(problem, state), _plane_terms(problem, state))


def residual_vector(problem: Problem, layout: Layout, x: np.ndarray) -> np.ndarray:
    """Point residuals (N,) in sensor units (metres), plane point residuals (M,) weighted, then the
    field prior's rows (F,)."""
    return _residuals(problem, _evaluate(problem, layout, x))


def _residuals(problem: Problem, evaluation: _Evaluation) -> np.ndarray:
    cameras, fields = _prior_entries(problem)
    prior = problem.prior_weight * evaluation.state.fields[cameras, fields]
    points, planes = evaluation.points, evaluation.planes
    return np.concatenate(
        [points.residuals / points.factors, problem.plane_weights * planes.residuals / planes.factors, prior]
    )


def left_jacobians(rotvecs: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians (N, 3, 3) of rotation vectors (N, 3): ``exp(w + d) ~ exp(J_l(w) d) exp(w)``."""
    angles = np.linalg.norm(rotvecs, axis=1)[:, None, None]
    small = angles < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, angles)
    x, y, z = rotvecs.T
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    first = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)
    second = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + first * k + second * (k @ k)


def _left_maps(rotvecs: np.ndarray, width: int) -> np.ndarray:
    """(B, width, width): the left Jacobian of each rotation vector (B, 3) on a block's first three
    entries, identity on the rest; carries a block's derivatives by a turn to those by its unknowns."""
    maps = np.broadcast_to(np.eye(width), (len(rotvecs), width, width)).copy()
    maps[:, :3, :3] = left_jacobians(rotvecs)
    return maps


def _plane_maps(problem: Problem, state: State) -> np.ndarray:
    """(S, 4, 3): a plane's turn (3) to its two tangent parameters (``J_l T``), its offset to itself."""
    maps = np.zeros((len(problem.plane_offsets), PLANE_PARAMS + 1, PLANE_PARAMS))
    maps[:, :3, :PLANE_TANGENTS] = left_jacobians(state.plane_rotvecs) @ problem.plane_tangents
    maps[:, 3, PLANE_TANGENTS] = 1.0
    return maps


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products (N, 3) of a and b (N, 3); np.cross's generality (moved axes, copies)
    costs twice this on long arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True, slots=True, eq=False)
class _Derivatives:
    """Derivatives of the (weighted) residuals ``rho`` of some rows, before the left Jacobians and
    the whitening: by their camera's turn (N, 3), translation (N, 3) and scale (N,), by its field
    coefficient ``j`` as ``field * basis[:, j]`` ((N,), (N, K)); ``other``: by their cube's turn
    and translation (N, 6), or by their plane's turn and offset (N, 4)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    field: np.ndarray
    basis: np.ndarray
    other: np.ndarray

    def camera(self, rows: slice) -> np.ndarray:
        """The camera block's derivatives (rows, 7 + K): rotation, translation, scale, field terms."""
        return np.column_stack(
            [self.rotation[rows], self.translation[rows], self.scale[rows], self.basis[rows] * self.field[rows, None]]
        )


def _camera_derivatives(
    terms: _Terms, weights: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The camera's part of :class:`_Derivatives` for rows ``weights * r / (s * (1 + field))``."""
    inverse = (weights / terms.factors)[:, None]
    # d rho / d s and d rho / d c_j share  w = m . R_c q - r  (rho as in the module docstring).
    shared = (np.einsum("ni,ni->n", terms.normals, terms.rotated) - terms.residuals) * weights
    return (
        _cross(terms.rotated, terms.normals) * inverse,
        terms.normals * inverse,
        shared / (terms.scales**2 * terms.gains),
        shared / (terms.scales * terms.gains**2),
    )


def _point_derivatives(problem: Problem, terms: _Terms) -> _Derivatives:
    rotation, translation, scale, field = _camera_derivatives(terms, 1.0)
    cube = np.column_stack([_cross(terms.normals, terms.offsets) / terms.factors[:, None], -translation])
    return _Derivatives(rotation, translation, scale, field, problem.basis, cube)


def _plane_derivatives(problem: Problem, terms: _Terms) -> _Derivatives:
    rotation, translation, scale, field = _camera_derivatives(terms, problem.plane_weights)
    inverse = problem.plane_weights / terms.factors
    # A turn w of the normal moves it by  dn = w x n,  so  d r / d w = n x p  with p the placed point;
    # the plane's map carries the turn to the tangent parameters a (w = J_l T da, see _plane_maps).
    plane = np.column_stack([_cross(terms.normals, terms.offsets) * inverse[:, None], -inverse])
    return _Derivatives(rotation, translation, scale, field, problem.plane_basis, plane)


@dataclass(frozen=True, slots=True, eq=False)
class Preconditioner:
    """A block-diagonal change of variables ``x = x0 + B z`` that whitens each camera and cube block.

    ``camera`` (C, 7 + K, 7 + K), ``cube`` (P, 6, 6) and ``plane`` (S, 3, 3) padded blocks (zero
    where not free); ``matrix`` the sparse B (size, size). Within a camera the scale, the field and the pose are
    strongly correlated (a field term over a small patch of the image looks like the scale plus a
    tilt); whitening them keeps the normal equations well conditioned (and the inner iterations of
    the finite-difference check's iterative solver few). A block-diagonal B keeps the Jacobian's
    sparsity pattern.
    """

    camera: np.ndarray
    cube: np.ndarray
    plane: np.ndarray
    matrix: csr_matrix


def identity_preconditioner(problem: Problem, layout: Layout) -> Preconditioner:
    """No change of variables: Jacobians with respect to ``x`` itself."""
    width = layout.camera_columns.shape[1]
    valid = layout.camera_valid
    camera = np.eye(width)[None] * (valid[:, :, None] & valid[:, None, :])
    cube = np.broadcast_to(np.eye(POSE_PARAMS), (len(problem.positions), POSE_PARAMS, POSE_PARAMS))
    plane = np.broadcast_to(np.eye(PLANE_PARAMS), (len(problem.plane_offsets), PLANE_PARAMS, PLANE_PARAMS))
    return Preconditioner(camera, cube, plane, identity(layout.size, format="csr"))


def _whitening(gram: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``L^-T`` on the valid entries of ``gram = L L^T`` (zero elsewhere), so that ``B^T gram B = I``."""
    block = np.zeros_like(gram)
    sub = gram[np.ix_(valid, valid)]
    sub = sub + np.eye(len(sub)) * max(float(np.trace(sub)), 1.0) * GRAM_REGULARISATION
    block[np.ix_(valid, valid)] = np.linalg.inv(np.linalg.cholesky(sub)).T
    return block


def _block_matrix(blocks: Sequence[tuple[np.ndarray, np.ndarray]], size: int) -> csr_matrix:
    """Sparse (size, size) matrix from (columns, square block) pairs on the diagonal."""
    rows = [np.repeat(columns, len(columns)) for columns, _ in blocks]
    cols = [np.tile(columns, len(columns)) for columns, _ in blocks]
    data = [block.ravel() for _, block in blocks]
    return coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size)).tocsr()


def _sandwich(grams: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """``M^T G M`` per block: the Gram matrix of derivatives carried through their maps ``M``."""
    return maps.transpose(0, 2, 1) @ grams @ maps


def make_preconditioner(problem: Problem, layout: Layout, x: np.ndarray) -> Preconditioner:
    """Whitening blocks from the Jacobian at ``x`` (see :class:`Preconditioner`)."""
    evaluation = _evaluate(problem, layout, x)
    state = evaluation.state
    valid = layout.camera_valid
    width = valid.shape[1]
    cameras, positions, planes = len(problem.serials), len(problem.positions), len(problem.plane_offsets)
    camera_grams = np.zeros((cameras, width, width))
    cube_grams = np.zeros((positions, POSE_PARAMS, POSE_PARAMS))
    plane_grams = np.zeros((planes, PLANE_PARAMS + 1, PLANE_PARAMS + 1))
    for runs, derivatives, other_grams in (
        (problem.point_runs, _point_derivatives(problem, evaluation.points), cube_grams),
        (problem.plane_runs, _plane_derivatives(problem, evaluation.planes), plane_grams),
    ):
        for rows, camera, other in runs:
            features, others = derivatives.camera(rows), derivatives.other[rows]
            camera_grams[camera] += features.T @ features
            other_grams[other] += others.T @ others
    camera_grams = _sandwich(camera_grams, _left_maps(state.camera_rotvecs, width))
    camera_grams[:, CAMERA_FIXED:, CAMERA_FIXED:] += problem.prior_weight**2 * np.eye(problem.terms)
    cube_grams = _sandwich(cube_grams, _left_maps(state.cube_rotvecs, POSE_PARAMS))
    plane_grams = _sandwich(plane_grams, _plane_maps(problem, state))
    camera = np.array([_whitening(gram, free) for gram, free in zip(camera_grams, valid, strict=True)])
    cube, plane = np.zeros_like(cube_grams), np.zeros_like(plane_grams)
    for whitened, grams in ((cube, cube_grams), (plane, plane_grams)):
        for k, gram in enumerate(grams):
            whitened[k] = _whitening(gram, np.ones(len(gram), dtype=bool))
    blocks = [(layout.camera_columns[c][valid[c]], camera[c][np.ix_(valid[c], valid[c])]) for c in range(cameras)]
    blocks += [(layout.cube_columns[k], cube[k]) for k in range(positions)]
    blocks += [(layout.plane_columns[j], plane[j]) for j in range(planes)]
    return Preconditioner(camera, cube, plane, _block_matrix(blocks, layout.size))


def _row_groups(problem: Problem, layout: Layout) -> list[tuple[slice, np.ndarray]]:
    """Every group of consecutive rows of the Jacobian that share their columns, with those columns:
    each run of point rows (its camera's free entries, then its cube's six), each run of plane
    point rows (its camera's, then its plane's three), and each camera's prior rows (its camera's
    whole block, because the preconditioner mixes a camera's entries). In row order."""
    camera_columns = [columns[free] for columns, free in zip(layout.camera_columns, layout.camera_valid, strict=True)]
    groups = []
    start = 0
    for runs, other_columns in ((problem.point_runs, layout.cube_columns), (problem.plane_runs, layout.plane_columns)):
        for rows, camera, other in runs:
            columns = np.concatenate([camera_columns[camera], other_columns[other]])
            groups.append((slice(start + rows.start, start + rows.stop), columns))
        start += int(runs.bounds[-1])
    for camera in np.flatnonzero(problem.field_free).tolist():
        groups.append((slice(start, start + problem.terms), camera_columns[camera]))
        start += problem.terms
    return groups


def _jacobian_blocks(
    problem: Problem, layout: Layout, evaluation: _Evaluation, precondition: Preconditioner
) -> Iterator[np.ndarray]:
    """The Jacobian of the residuals at ``evaluation`` with respect to ``z`` of ``precondition``
    (``x = x0 + B z``), group by group of :func:`_row_groups`: (rows, columns) dense each."""
    state = evaluation.state
    valid = layout.camera_valid
    # A block's left Jacobian and its whitening fold into one small map, applied once per run.
    camera_maps = [
        block[:, free]
        for block, free in zip(
            _left_maps(state.camera_rotvecs, valid.shape[1]) @ precondition.camera, valid, strict=True
        )
    ]
    for runs, derivatives, maps in (
        (
            problem.point_runs,
            _point_derivatives(problem, evaluation.points),
            _left_maps(state.cube_rotvecs, POSE_PARAMS) @ precondition.cube,
        ),
        (
            problem.plane_runs,
            _plane_derivatives(problem, evaluation.planes),
            _plane_maps(problem, state) @ precondition.plane,
        ),
    ):
        for rows, camera, other in runs:
            yield np.hstack([derivatives.camera(rows) @ camera_maps[camera], derivatives.other[rows] @ maps[other]])
    for camera in np.flatnonzero(problem.field_free).tolist():
        yield problem.prior_weight * precondition.camera[camera, CAMERA_FIXED:][:, valid[camera]]


@dataclass(frozen=True, slots=True, eq=False)
class Sparsity:
    """The Jacobian's fixed CSR structure ``indptr``, ``indices``: the rows of :func:`_row_groups`."""

    indptr: np.ndarray
    indices: np.ndarray


def make_sparsity(problem: Problem, layout: Layout) -> Sparsity:
    """The CSR structure shared by every Jacobian of this problem (with or without preconditioner)."""
    groups = _row_groups(problem, layout)
    empty = np.empty(0, dtype=np.int64)
    counts = np.concatenate([empty, *(np.full(rows.stop - rows.start, len(columns)) for rows, columns in groups)])
    indices = np.concatenate([empty, *(np.tile(columns, rows.stop - rows.start) for rows, columns in groups)])
    indptr = np.concatenate([[0], np.cumsum(counts)])
    # scipy picks the index type once (32 bits where it fits); every Jacobian reuses these arrays uncopied.
    pattern = csr_matrix((np.ones(len(indices)), indices, indptr), shape=(len(counts), layout.size))
    return Sparsity(pattern.indptr, pattern.indices)


def jacobian_matrix(
    problem: Problem,
    layout: Layout,
    sparsity: Sparsity,
    x: np.ndarray,
    preconditioner: Preconditioner | None = None,
) -> csr_matrix:
    """The analytic Jacobian of :func:`residual_vector` at ``x``, sparse (N + M + F, size).

    With a ``preconditioner`` it is the Jacobian with respect to ``z``, where ``x = x0 + B z``.
    """
    precondition = preconditioner or identity_preconditioner(problem, layout)
    data = np.empty(len(sparsity.indices))
    blocks = _jacobian_blocks(problem, layout, _evaluate(problem, layout, x), precondition)
    for (rows, _), block in zip(_row_groups(problem, layout), blocks, strict=True):
        data[sparsity.indptr[rows.start] : sparsity.indptr[rows.stop]] = block.ravel()
    return csr_matrix((data, sparsity.indices, sparsity.indptr), shape=(len(sparsity.indptr) - 1, layout.size))


def sparsity_pattern(layout: Layout, sparsity: Sparsity) -> csr_matrix:
    """The Jacobian's non-zero pattern, for finite differences with ``jac_sparsity``."""
    shape = (len(sparsity.indptr) - 1, layout.size)
    return csr_matrix((np.ones(len(sparsity.indices)), sparsity.indices, sparsity.indptr), shape=shape)


def _subsample(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


@dataclass(frozen=True, slots=True, eq=False)
class _PlaneRows:
    """The shared planes of a problem and their points (see :class:`Problem`)."""

    serials: tuple[tuple[str, ...], ...]
    normals: np.ndarray
    offsets: np.ndarray
    tangents: np.ndarray
    points: np.ndarray
    camera: np.ndarray
    index: np.ndarray
    weights: np.ndarray
    basis: np.ndarray
    rejected: tuple[RejectedPlane, ...]


def _plane_rows(
    used: Sequence[CubeObservation],
    serials: Sequence[str],
    free: np.ndarray,
    cameras: Mapping[str, CameraState],
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics],
    rng: np.random.Generator,
) -> _PlaneRows:
    """Group the observations' scene planes across cameras (starting poses and corrections), keep
    those that pass the flatness and consistency checks (``calibration.scene_planes.screen_planes``)
    and gather each camera's points of each shared plane; the plane starts as the fit to all of them.

    Only cameras whose field is ``free`` (C,) take part: the planes are there to pin the field
    where the cube never was; a rigid camera's planes would carry its unmodelled field (a
    millimetre or more bow over a wall) into its pose.
    """
    terms = len(field_terms(params.field_order))
    with_field = {serial for serial, is_free in zip(serials, free, strict=True) if is_free}
    planar = [o for o in used if o.serial in with_field and o.scene_planes] if params.scene_planes else []
    poses = {o.serial: cameras[o.serial].T_reference_from_camera for o in planar}
    screening = screen_planes(planar, poses, {serial: cameras[serial].correction.scale for serial in poses})
    groups = screening.groups
    camera_index = {serial: i for i, serial in enumerate(serials)}
    members, normals, offsets, tangents = [], [], [], []
    points, camera, index, weights, basis = [], [], [], [], []
    for j, group in enumerate(groups):
        placed, centres = [], []
        for serial, planes in sorted(group.items()):
            chosen = _subsample(np.arange(sum(len(plane.points) for plane in planes)), params.max_points_per_plane, rng)
            sample = np.concatenate([plane.points for plane in planes])[chosen]
            pixels = np.concatenate([plane.pixels for plane in planes])[chosen]
            counts = np.array([plane.inliers for plane in planes], dtype=np.float64)
            rms = float(np.sqrt(np.sum(counts * np.array([plane.rms_m for plane in planes]) ** 2) / counts.sum()))
            camera_intrinsics = intrinsics.get(serial)
            uv = None if camera_intrinsics is None else pixel_uv(pixels, camera_intrinsics)
            points.append(sample)
            camera.append(np.full(len(sample), camera_index[serial]))
            index.append(np.full(len(sample), j))
            # Stereo depth noise grows with depth squared: sigma = a z^2, a from the plane's own scatter.
            depth_sq = sample[:, 2] ** 2
            noise = rms / np.sqrt(np.mean(depth_sq**2)) * depth_sq
            weights.append(np.minimum(1.0, params.point_sigma_m / np.maximum(noise, np.finfo(float).tiny)))
            basis.append(np.zeros((len(sample), terms)) if uv is None else field_basis(uv, params.field_order))
            factors = cameras[serial].correction.factors(uv) if uv is not None else cameras[serial].correction.scale
            pose = poses[serial]
            placed.append(apply_transform(pose, sample * np.reshape(factors, (-1, 1))))
            centres.append(pose[:3, 3])
        normal, offset, _ = fit_plane(np.concatenate(placed), np.mean(centres, axis=0))
        members.append(tuple(sorted(group)))
        normals.append(normal)
        offsets.append(offset)
        tangents.append(null_space(normal[None, :]))
    return _PlaneRows(
        serials=tuple(members),
        normals=np.array(normals).reshape(-1, 3),
        offsets=np.array(offsets, dtype=np.float64),
        tangents=np.array(tangents).reshape(-1, 3, PLANE_TANGENTS),
        points=np.concatenate(points) if points else np.empty((0, 3)),
        camera=np.concatenate(camera).astype(np.int64) if camera else np.empty(0, dtype=np.int64),
        index=np.concatenate(index).astype(np.int64) if index else np.empty(0, dtype=np.int64),
        weights=np.concatenate(weights) if weights else np.empty(0),
        basis=np.concatenate(basis) if basis else np.empty((0, terms)),
        rejected=screening.rejected,
    )


def build_problem(
    observations: Sequence[CubeObservation],
    cameras: Mapping[str, CameraState],
    cube_poses: Mapping[str, np.ndarray],
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    field_cameras: frozenset[str] | None = None,
) -> Problem:
    """The problem over the ``observations`` of cameras in ``cameras`` at positions in ``cube_poses``.

    ``cameras`` and ``cube_poses`` (4, 4 ``T_reference_from_cube`` in the common labelling) are the
    starting values; ``symmetries`` maps ``(serial, position)`` to its index (see
    ``ResolvedSymmetry``); observations without one are left out. ``field_cameras``: whose field may
    be free (default: all), subject to ``params`` and to having ``intrinsics`` (serial -> depth
    intrinsics). With ``params.scene_planes`` the scene planes of the cameras with a free field
    become shared planes (see :func:`_plane_rows`).
    """
    intrinsics = intrinsics or {}
    if reference not in cameras:
        raise CalibrationError(f"the reference camera {reference} has no starting pose")
    used = [
        o
        for o in observations
        if o.serial in cameras and o.position in cube_poses and (o.serial, o.position) in symmetries
    ]
    serials = (reference, *sorted({o.serial for o in used} - {reference}))
    positions = tuple(sorted({o.position for o in used}))
    camera_index = {serial: i for i, serial in enumerate(serials)}
    position_index = {position: i for i, position in enumerate(positions)}
    terms = len(field_terms(params.field_order))
    rng = np.random.default_rng(params.seed)
    points, normals, half_edges, owner, basis = [], [], [], [], []
    for index, observation in enumerate(used):
        rotation = cube_rotations()[symmetries[(observation.serial, observation.position)]]
        camera_intrinsics = intrinsics.get(observation.serial)
        for face_index, face in enumerate(observation.faces):
            sample = _subsample(face.points, params.max_points_per_face, rng)
            points.append(sample)
            # Face +k of the observation's labelling has normal S^T e_k = S[k] in the common labelling.
            normals.append(np.broadcast_to(rotation[face_index], sample.shape))
            half_edges.append(np.full(len(sample), observation.edge_m / 2))
            owner.append(np.full(len(sample), index))
            basis.append(
                np.zeros((len(sample), terms))
                if camera_intrinsics is None
                else field_basis(normalised_pixels(camera_intrinsics, sample), params.field_order)
            )
    counts = {serial: sum(o.serial == serial for o in used) for serial in serials}
    free = np.array(
        [
            params.depth_self_calibration
            and serial in intrinsics
            and counts[serial] >= params.min_field_observations
            and (field_cameras is None or serial in field_cameras)
            for serial in serials
        ],
        dtype=bool,
    )
    fields = np.zeros((len(serials), terms))
    for i, serial in enumerate(serials):
        correction = cameras[serial].correction
        if free[i] and len(correction.coeffs) == terms:
            fields[i] = correction.coeffs
    sizes = tuple((intrinsics[s].width, intrinsics[s].height) if s in intrinsics else (0, 0) for s in serials)
    planes = _plane_rows(used, serials, free, cameras, params, intrinsics, rng)
    obs_camera = np.array([camera_index[o.serial] for o in used], dtype=np.int64)
    obs_position = np.array([position_index[o.position] for o in used], dtype=np.int64)
    owner = np.concatenate(owner).astype(np.int64) if used else np.empty(0, dtype=np.int64)
    return Problem(
        serials=serials,
        image_sizes=sizes,
        positions=positions,
        observations=tuple(used),
        obs_camera=obs_camera,
        obs_position=obs_position,
        points=np.concatenate(points) if used else np.empty((0, 3)),
        normals=np.concatenate(normals) if used else np.empty((0, 3)),
        half_edges=np.concatenate(half_edges) if used else np.empty(0),
        owner=owner,
        basis=np.concatenate(basis) if used else np.empty((0, terms)),
        field_free=free,
        camera_poses=np.array([cameras[s].T_reference_from_camera for s in serials]),
        cube_poses=np.array([cube_poses[p] for p in positions]) if positions else np.empty((0, 4, 4)),
        scales=np.array([cameras[s].correction.scale for s in serials]),
        fields=fields,
        prior_weight=params.point_sigma_m / params.field_prior_rms,
        field_order=params.field_order,
        plane_serials=planes.serials,
        plane_normals=planes.normals,
        plane_offsets=planes.offsets,
        plane_tangents=planes.tangents,
        plane_points=planes.points,
        plane_camera=planes.camera,
        plane_index=planes.index,
        plane_weights=planes.weights,
        plane_basis=planes.basis,
        point_runs=find_runs(obs_camera[owner], obs_position[owner]),
        plane_runs=find_runs(planes.camera, planes.index),
        rejected_planes=planes.rejected,
    )


@dataclass(frozen=True, slots=True, eq=False)
class Solution:
    """A solved problem: the solver's ``optimum`` (in the preconditioned variables ``z``), ``normal``
    (size, size) ``J^T J`` of its loss-weighted Jacobian in ``z`` there, the ``state`` at
    ``x = x0 + B z`` and the same as :class:`CameraState` per serial and cube pose per position."""

    problem: Problem
    layout: Layout
    preconditioner: Preconditioner
    x: np.ndarray
    state: State
    optimum: OptimizeResult
    normal: np.ndarray
    cameras: dict[str, CameraState]
    cube_poses: dict[str, np.ndarray]

    def observation_rms_m(self) -> np.ndarray:
        """RMS point residual (O,) of every used observation, sensor units (metres)."""
        residuals = self.optimum.fun[: len(self.problem.points)]
        count = len(self.problem.observations)
        sums = np.bincount(self.problem.owner, residuals**2, minlength=count)
        return np.sqrt(sums / np.maximum(np.bincount(self.problem.owner, minlength=count), 1))

    def uncertainty(self) -> dict[str, PoseUncertainty]:
        """1-sigma pose uncertainty per camera from the Jacobian at the solution (see ``uncertainty``)."""
        columns = {
            serial: self.layout.camera_columns[i, :POSE_PARAMS]
            for i, serial in enumerate(self.problem.serials)
            if i > 0
        }
        optimum = self.optimum
        return pose_uncertainty(self.normal, len(optimum.fun), self.preconditioner.matrix, optimum.cost, columns)

    def shared_planes(self) -> tuple[SharedPlane, ...]:
        """The shared planes as solved, with their points' RMS residual (sensor units)."""
        problem = self.problem
        start = len(problem.points)
        residuals = self.optimum.fun[start : start + len(problem.plane_points)] / problem.plane_weights
        planes = []
        for j, serials in enumerate(problem.plane_serials):
            mine = residuals[problem.plane_index == j]
            rms_mm = float(np.sqrt(np.mean(mine**2)) * M_TO_MM)
            normal = self.state.plane_normals[j]
            planes.append(SharedPlane(normal, float(self.state.plane_offsets[j]), serials, len(mine), rms_mm))
        return tuple(planes)


def _robust_cost(residuals: np.ndarray, params: RefinementParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Half the robust sum of squares (metres^2) of residuals (R,) metres, the loss's slope (R,) and
    the Gauss-Newton weights (R,) of the rows, as scipy's least_squares takes them: its model of
    the cost is ``sum(weights * (J p)^2) / 2 + (slope * r) . J p``."""
    scale = params.robust_scale_m
    values, slope, curvature = LOSSES[params.robust_loss]((residuals / scale) ** 2)
    weights = np.maximum(slope + 2 * curvature * (residuals / scale) ** 2, EPS)
    return 0.5 * scale**2 * float(np.sum(values)), slope, weights


def _normal_equations(
    groups: Sequence[tuple[slice, np.ndarray]],
    blocks: Iterable[np.ndarray],
    weights: np.ndarray,
    residuals: np.ndarray,
    size: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``J^T diag(weights) J`` (size, size) and ``J^T residuals`` (size,) of the Jacobian given by its
    row groups (see :func:`_row_groups`, :func:`_jacobian_blocks`): one dense product per group."""
    normal, gradient = np.zeros((size, size)), np.zeros(size)
    for (rows, columns), block in zip(groups, blocks, strict=True):
        normal[np.ix_(columns, columns)] += block.T @ (block * weights[rows, None])
        gradient[columns] += block.T @ residuals[rows]
    return normal, gradient


def _trust_region_step(
    eigenvalues: np.ndarray, vectors: np.ndarray, gradient: np.ndarray, radius: float, alpha: float, rows: int
) -> tuple[np.ndarray, float]:
    """The step ``p`` of least ``|J p + r|`` within ``|p| <= radius`` and its Levenberg-Marquardt
    parameter ``alpha``, from ``J^T J = V diag(eigenvalues) V^T`` (eigenvalues ascending) and the
    gradient ``J^T r``: the Gauss-Newton step if it fits, else ``(J^T J + alpha I) p = -J^T r``
    with ``|p| = radius`` to 1 % (More 1977, as scipy's least_squares solves it; ``alpha`` the
    previous step's value warm-starts it)."""
    projected = vectors.T @ gradient
    singular = np.sqrt(np.maximum(eigenvalues, 0.0))
    full_rank = rows >= len(gradient) and singular[0] > EPS * rows * singular[-1]

    def excess(a: float) -> tuple[float, float]:
        """``|p(a)| - radius`` and its derivative in ``a``."""
        denominator = eigenvalues + a
        length = float(np.linalg.norm(projected / denominator))
        return length - radius, -float(np.sum(projected**2 / denominator**3)) / length

    if full_rank:
        step = -vectors @ (projected / eigenvalues)
        if np.linalg.norm(step) <= radius:
            return step, 0.0
    upper = float(np.linalg.norm(projected)) / radius
    lower = 0.0
    if full_rank:
        value, slope = excess(0.0)
        lower = -value / slope
    elif alpha == 0:
        alpha = max(1e-3 * upper, (lower * upper) ** 0.5)
    for _ in range(TRUST_REGION_ITERATIONS):
        if not lower <= alpha <= upper:
            alpha = max(1e-3 * upper, (lower * upper) ** 0.5)
        value, slope = excess(alpha)
        if value < 0:
            upper = alpha
        ratio = value / slope
        lower = max(lower, alpha - ratio)
        alpha -= (value + radius) * ratio / radius
        if abs(value) < TRUST_REGION_RTOL * radius:
            break
    step = -vectors @ (projected / (eigenvalues + alpha))
    return step * (radius / np.linalg.norm(step)), alpha


def _radius_update(radius: float, actual: float, predicted: float, step_norm: float) -> tuple[float, float]:
    """The next trust-region radius and the ratio of the actual to the predicted cost reduction."""
    ratio = actual / predicted if predicted > 0 else float(predicted == actual == 0)
    if ratio < 0.25:
        return 0.25 * step_norm, ratio
    if ratio > 0.75 and step_norm > 0.95 * radius:
        return 2.0 * radius, ratio
    return radius, ratio


def trust_region_solve(
    residuals: Callable[[np.ndarray], np.ndarray],
    normal_equations: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    size: int,
    params: RefinementParams,
) -> tuple[OptimizeResult, np.ndarray]:
    """Robust least squares from ``z = 0`` over ``size`` unknowns: scipy's trust-region reflective
    method without bounds (``least_squares(method="trf", x_scale="jac")`` with ``params``' loss,
    tolerance ``SOLVER_TOLERANCE`` and at most ``params.max_evaluations`` residual evaluations),
    each step solved exactly from the dense normal equations.

    ``normal_equations(z, weights, r)``: ``J^T diag(weights) J`` and ``J^T r`` of the Jacobian at
    ``z``, where ``residuals`` was evaluated last. There are only a few hundred unknowns however
    many rows, so the normal equations and their eigendecomposition cost about one Jacobian, where
    scipy's iterative inner solver took ~60 products with the whole Jacobian per step. Returns the
    optimum as scipy's (``x``, ``cost``, ``fun`` (residuals, without the loss), ``grad``,
    ``optimality``, ``nfev``, ``njev``, ``status``, ``success``) and ``J^T J`` (size, size) of the
    loss-weighted Jacobian there.
    """
    z = np.zeros(size)
    f = residuals(z)
    evaluations, linearisations = 1, 1
    cost, slope, weights = _robust_cost(f, params)
    normal, gradient = normal_equations(z, weights, slope * f)
    # x_scale="jac": the unknowns scaled by the loss-weighted Jacobian's column norms, never shrinking.
    column_norms = np.sqrt(np.diag(normal))
    column_norms[column_norms == 0] = 1.0
    radius, alpha, status = 1.0, 0.0, 0
    while True:
        if np.linalg.norm(gradient, ord=np.inf) < SOLVER_TOLERANCE:
            status = 1
        if status or evaluations == params.max_evaluations:
            break
        scale = 1.0 / column_norms
        hessian, scaled_gradient = normal * np.outer(scale, scale), scale * gradient
        eigenvalues, vectors = np.linalg.eigh(hessian)
        reduction = -1.0
        while reduction <= 0 and evaluations < params.max_evaluations:
            scaled_step, alpha = _trust_region_step(eigenvalues, vectors, scaled_gradient, radius, alpha, len(f))
            predicted = -(0.5 * scaled_step @ hessian @ scaled_step + scaled_gradient @ scaled_step)
            step = scale * scaled_step
            candidate = z + step
            f_new = residuals(candidate)
            evaluations += 1
            scaled_norm = float(np.linalg.norm(scaled_step))
            if not np.all(np.isfinite(f_new)):
                radius = 0.25 * scaled_norm
                continue
            reduction = cost - _robust_cost(f_new, params)[0]
            new_radius, ratio = _radius_update(radius, reduction, predicted, scaled_norm)
            small_cost = reduction < SOLVER_TOLERANCE * cost and ratio > 0.25
            small_step = np.linalg.norm(step) < SOLVER_TOLERANCE * (SOLVER_TOLERANCE + np.linalg.norm(z))
            status = 4 if small_cost and small_step else 2 if small_cost else 3 if small_step else 0
            if status:
                break
            alpha *= radius / new_radius
            radius = new_radius
        if reduction > 0:
            z, f = candidate, f_new
            linearisations += 1
            cost, slope, weights = _robust_cost(f, params)
            normal, gradient = normal_equations(z, weights, slope * f)
            column_norms = np.maximum(np.sqrt(np.diag(normal)), column_norms)
    optimum = OptimizeResult(
        x=z,
        cost=cost,
        fun=f,
        grad=gradient,
        optimality=float(np.linalg.norm(gradient, ord=np.inf)),
        nfev=evaluations,
        njev=linearisations,
        status=status,
        success=status > 0,
    )
    return optimum, normal


def solve(problem: Problem, params: RefinementParams, jacobian: str = "analytic") -> Solution:
    """Solve one problem: robust least squares in the whitened variables of :func:`make_preconditioner`.

    ``jacobian``: ``"analytic"`` (default: :func:`trust_region_solve` on the normal equations of the
    analytic Jacobian) or ``"2-point"``: scipy's least_squares itself, the same method with finite
    differences on the Jacobian's sparsity pattern and its iterative inner solver; slower, an
    independent check of both the analytic Jacobian and the solver.
    """
    layout = make_layout(problem)
    x0 = initial_vector(problem, layout)
    preconditioner = make_preconditioner(problem, layout, x0)
    matrix = preconditioner.matrix

    # The solver asks for the normal equations where it has just evaluated the residuals.
    @lru_cache(maxsize=1)
    def evaluated(z: bytes) -> _Evaluation:
        return _evaluate(problem, layout, x0 + matrix @ np.frombuffer(z))

    def residuals(z: np.ndarray) -> np.ndarray:
        return _residuals(problem, evaluated(z.tobytes()))

    if jacobian == "analytic":
        groups = _row_groups(problem, layout)

        def normal_equations(z: np.ndarray, weights: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            blocks = _jacobian_blocks(problem, layout, evaluated(z.tobytes()), preconditioner)
            return _normal_equations(groups, blocks, weights, r, layout.size)

        optimum, normal = trust_region_solve(residuals, normal_equations, layout.size, params)
    elif jacobian == "2-point":
        optimum = least_squares(
            residuals,
            np.zeros(layout.size),
            jac="2-point",
            jac_sparsity=sparsity_pattern(layout, make_sparsity(problem, layout)),
            method="trf",
            x_scale="jac",
            loss=params.robust_loss,
            f_scale=params.robust_scale_m,
            max_nfev=params.max_evaluations,
            ftol=SOLVER_TOLERANCE,
            xtol=SOLVER_TOLERANCE,
            gtol=SOLVER_TOLERANCE,
            tr_solver="lsmr",
            tr_options={"atol": LSMR_TOLERANCE, "btol": LSMR_TOLERANCE},
        )
        normal = (optimum.jac.T @ optimum.jac).toarray()
    else:
        raise CalibrationError(f"solve: jacobian must be 'analytic' or '2-point', got {jacobian!r}")
    x = x0 + matrix @ optimum.x
    state = unpack(problem, layout, x)
    cameras, cubes = _camera_states(problem, state), _cube_states(problem, state)
    return Solution(problem, layout, preconditioner, x, state, optimum, normal, cameras, cubes)


def _camera_states(problem: Problem, state: State) -> dict[str, CameraState]:
    cameras = {}
    for i, serial in enumerate(problem.serials):
        width, height = problem.image_sizes[i]
        coeffs = tuple(float(c) for c in state.fields[i]) if problem.field_free[i] else ()
        correction = DepthCorrection(float(state.scales[i]), coeffs, problem.field_order, width, height)
        cameras[serial] = CameraState(
            make_transform(state.camera_rotations[i], state.camera_translations[i]), correction
        )
    return cameras


def _cube_states(problem: Problem, state: State) -> dict[str, np.ndarray]:
    return {
        position: make_transform(state.cube_rotations[k], state.cube_translations[k])
        for k, position in enumerate(problem.positions)
    }


@dataclass(frozen=True, slots=True, eq=False)
class GlobalFit:
    """One robust global fit: the final ``solution`` and the observations dropped as ``outliers``
    with their RMS residual in metres after the first solve."""

    solution: Solution
    outliers: tuple[tuple[CubeObservation, float], ...]

    @property
    def inliers(self) -> tuple[CubeObservation, ...]:
        """The observations the final solve used."""
        return self.solution.problem.observations


def fit_global(
    observations: Sequence[CubeObservation],
    cameras: Mapping[str, CameraState],
    cube_poses: Mapping[str, np.ndarray],
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    field_cameras: frozenset[str] | None = None,
    reject_outliers: bool = True,
) -> GlobalFit:
    """Solve, drop observations far off (see ``RefinementParams``), and solve once more from there."""
    problem = build_problem(observations, cameras, cube_poses, symmetries, reference, params, intrinsics, field_cameras)
    solution = solve(problem, params)
    if not reject_outliers or not problem.observations:
        return GlobalFit(solution, ())
    rms = solution.observation_rms_m()
    limit = max(params.outlier_factor * float(np.median(rms)), params.outlier_floor_m)
    bad = rms > limit
    if not bad.any():
        return GlobalFit(solution, ())
    kept = [o for o, drop in zip(problem.observations, bad, strict=True) if not drop]
    outliers = tuple((o, float(r)) for o, r, drop in zip(problem.observations, rms, bad, strict=True) if drop)
    # Warm start from the first solve: poses, scales and fields are already close.
    problem = build_problem(
        kept, solution.cameras, solution.cube_poses, symmetries, reference, params, intrinsics, field_cameras
    )
    return GlobalFit(solve(problem, params), outliers)


def _fold_solver(
    fit: GlobalFit,
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None,
    field_cameras: frozenset[str] | None,
) -> Callable[[Sequence[CubeObservation]], FoldModel]:
    """Re-solve a fit on a subset of its inliers (warm start, no second outlier pass)."""
    solution = fit.solution

    def solve_subset(subset: Sequence[CubeObservation]) -> FoldModel:
        problem = build_problem(
            subset, solution.cameras, solution.cube_poses, symmetries, reference, params, intrinsics, field_cameras
        )
        solved = solve(problem, params)
        return FoldModel(
            {s: c.T_reference_from_camera for s, c in solved.cameras.items()},
            {s: c.correction for s, c in solved.cameras.items()},
        )

    return solve_subset


def _holdout(
    fit: GlobalFit,
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None,
    field_cameras: frozenset[str] | None = None,
) -> dict[str, HeldOutError]:
    folds = holdout_folds(fit.solution.problem.positions, params.holdout_folds)
    # The same share of plane points as of face points keeps the two in the full solve's balance.
    share = params.holdout_points_per_face / params.max_points_per_face
    fold_params = replace(
        params,
        max_points_per_face=params.holdout_points_per_face,
        max_points_per_plane=max(PLANE_POINTS_MIN, round(params.max_points_per_plane * share)),
    )
    solver = _fold_solver(fit, symmetries, reference, fold_params, intrinsics, field_cameras)
    return holdout_check(fit.inliers, symmetries, folds, solver, intrinsics)


def _field_choice(
    rigid: Mapping[str, HeldOutError],
    with_field: Mapping[str, HeldOutError],
    candidates: Sequence[str],
    tolerance_mm: float,
) -> frozenset[str]:
    """Cameras whose held-out error (``HeldOutError.combined_mm``) is lower with their field than
    without, within ``tolerance_mm``; no held-out evidence keeps the simpler model."""
    keep = set()
    for serial in candidates:
        field_error, rigid_error = with_field.get(serial), rigid.get(serial)
        if field_error is None or rigid_error is None or field_error.count == 0 or rigid_error.count == 0:
            continue
        if field_error.combined_mm <= rigid_error.combined_mm + tolerance_mm:
            keep.add(serial)
    return frozenset(keep)


@dataclass(frozen=True, slots=True, eq=False)
class GlobalRefinement:
    """What :func:`refine_global_details` did: the chosen ``fit``, the cameras whose field was kept,
    held-out errors per camera of the rigid-and-scale model, of the model with every eligible field,
    and of the chosen one; ``timings_s``: seconds in "global_refinement" and "holdout" (empty
    without a clock)."""

    fit: GlobalFit
    field_cameras: frozenset[str]
    heldout_rigid: dict[str, HeldOutError]
    heldout_field: dict[str, HeldOutError]
    heldout: dict[str, HeldOutError]
    timings_s: dict[str, float] = field(default_factory=dict)


def can_refine(initial: CalibrationResult) -> bool:
    """True when the graph solution placed the reference camera, which the global solve holds fixed."""
    return any(camera.serial == initial.reference_camera for camera in initial.cameras)


def refine_global_details(
    observations: Sequence[CubeObservation],
    initial: CalibrationResult,
    params: RefinementParams = RefinementParams(),  # frozen, so one shared default is safe
    intrinsics: Mapping[str, Intrinsics] | None = None,
    clock: Callable[[], float] | None = None,
) -> GlobalRefinement:
    """The global solve with model selection on held-out positions (see the module docstring).

    Raises ``CalibrationError`` when ``initial`` did not place the reference camera (see
    :func:`can_refine`). ``clock`` (seconds, e.g. ``time.perf_counter``) turns on stage timings.
    """
    if not can_refine(initial):
        raise CalibrationError(f"the graph solution did not place the reference camera {initial.reference_camera}")
    timer = Stopwatch(clock)
    cameras = {c.serial: CameraState(c.T_reference_from_camera, DepthCorrection(1.0)) for c in initial.cameras}
    cube_poses = {pose.position: pose.T_reference_from_cube for pose in initial.cube_poses}
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    reference = initial.reference_camera
    known_outliers = {(o.serial, o.position) for o in initial.outliers}
    usable = [o for o in observations if (o.serial, o.position) not in known_outliers]
    rigid_params = replace(params, depth_self_calibration=False)
    rigid = fit_global(usable, cameras, cube_poses, symmetries, reference, rigid_params, intrinsics)
    timer.lap("global_refinement")
    folds = params.holdout_folds
    heldout_rigid = _holdout(rigid, symmetries, reference, rigid_params, intrinsics) if folds else {}
    timer.lap("holdout")
    if not params.depth_self_calibration:
        return GlobalRefinement(rigid, frozenset(), heldout_rigid, {}, heldout_rigid, timer.timings_s)
    start = rigid.solution
    with_fields = fit_global(rigid.inliers, start.cameras, start.cube_poses, symmetries, reference, params, intrinsics)
    with_fields = GlobalFit(with_fields.solution, rigid.outliers + with_fields.outliers)
    timer.lap("global_refinement")
    problem = with_fields.solution.problem
    candidates = frozenset(s for s, free in zip(problem.serials, problem.field_free, strict=True) if free)
    if not folds:
        return GlobalRefinement(with_fields, candidates, {}, {}, {}, timer.timings_s)
    heldout_field = _holdout(with_fields, symmetries, reference, params, intrinsics)
    timer.lap("holdout")
    chosen = _field_choice(heldout_rigid, heldout_field, sorted(candidates), params.field_tolerance_mm)
    heldout = {s: heldout_field[s] if s in chosen else heldout_rigid[s] for s in heldout_rigid}
    if chosen == candidates:
        return GlobalRefinement(with_fields, chosen, heldout_rigid, heldout_field, heldout, timer.timings_s)
    final = with_fields.solution
    refit = fit_global(
        with_fields.inliers, final.cameras, final.cube_poses, symmetries, reference, params, intrinsics, chosen, False
    )
    timer.lap("global_refinement")
    fit = GlobalFit(refit.solution, with_fields.outliers)
    return GlobalRefinement(fit, chosen, heldout_rigid, heldout_field, heldout, timer.timings_s)


def refine_global(
    observations: Sequence[CubeObservation],
    initial: CalibrationResult,
    rows: Sequence[Sequence[str]],
    params: RefinementParams = RefinementParams(),  # frozen, so one shared default is safe
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> CalibrationResult:
    """Calibrate with the global method, starting from the graph solution ``initial``.

    ``observations``: the same cube fits ``initial`` was computed from (camera frames, metres);
    ``rows``: serials per row, top row first; ``intrinsics``: serial -> depth intrinsics, needed for
    the depth fields (without, a camera gets only a scale). Returns a ``CalibrationResult`` with
    method ``"global"``: refined transforms, per-camera depth correction, 1-sigma uncertainty,
    held-out error and verdict; Table 1 from the depth-corrected observations.
    """
    if not can_refine(initial):
        return replace(initial, method=METHOD)  # nothing to refine: every camera is already uncalibrated
    details = refine_global_details(observations, initial, params, intrinsics)
    return assemble_result(initial, details, rows, intrinsics)


def assemble_result(
    initial: CalibrationResult,
    details: GlobalRefinement,
    rows: Sequence[Sequence[str]],
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> CalibrationResult:
    """The ``CalibrationResult`` of a global refinement (see :func:`refine_global`)."""
    solution = details.fit.solution
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    corrections = {serial: state.correction for serial, state in solution.cameras.items()}
    transforms = {serial: state.T_reference_from_camera for serial, state in solution.cameras.items()}
    corrected = correct_observations(details.fit.inliers, corrections, intrinsics)
    order = [initial.reference_camera, *(s for row in rows for s in row if s != initial.reference_camera)]
    reconstructions = reconstruct_positions(corrected, transforms, order)
    uncertainty = solution.uncertainty()
    cameras, uncalibrated = [], list(initial.uncalibrated)
    for camera in initial.cameras:
        if camera.serial not in solution.cameras:
            reason = "none of its observations was left for the global solve (all were outliers)"
            uncalibrated.append(UncalibratedCamera(camera.serial, camera.row, camera.col, reason))
            continue
        residual_mm, residual_deg = camera_residuals(camera.serial, reconstructions)
        positions = tuple(r.position for r in reconstructions if camera.serial in r.serials and len(r.serials) > 1)
        heldout = details.heldout.get(camera.serial)
        pose_sigma = uncertainty.get(camera.serial, PoseUncertainty(0.0, 0.0))
        rating, reason = verdict(camera.serial == initial.reference_camera, len(positions), pose_sigma, heldout)
        correction = corrections[camera.serial]
        cameras.append(
            replace(
                camera,
                T_reference_from_camera=transforms[camera.serial],
                depth_scale=camera.depth_scale,
                residual_mm=residual_mm,
                residual_deg=residual_deg,
                observations=len(positions),
                positions=positions,
                depth_correction=correction,
                uncertainty_deg=pose_sigma.rotation_deg,
                uncertainty_mm=pose_sigma.translation_mm,
                heldout_mm=heldout.heldout_mm if heldout else None,
                heldout_deg=heldout.heldout_deg if heldout else None,
                verdict=rating,
                verdict_reason=reason,
            )
        )
    outliers = [*initial.outliers, *(_outlier(o, rms, solution, symmetries) for o, rms in details.fit.outliers)]
    members = {r.position: r.serials for r in reconstructions}
    return replace(
        initial,
        method=METHOD,
        cameras=tuple(cameras),
        uncalibrated=tuple(uncalibrated),
        outliers=tuple(outliers),
        metrics=table1_from_reconstructions(reconstructions, rows),
        cube_poses=tuple(
            CubePose(position, pose, members.get(position, ())) for position, pose in solution.cube_poses.items()
        ),
        scene_planes=solution.shared_planes(),
        rejected_planes=solution.problem.rejected_planes,
    )


def _outlier(
    observation: CubeObservation, rms_m: float, solution: Solution, symmetries: Mapping[tuple[str, str], int]
) -> OutlierObservation:
    """An observation the global solve dropped, with its cube's distance and angle to the solved cube."""
    reason = f"{OUTLIER_PREFIX}: RMS residual {rms_m * M_TO_MM:.1f} mm, far above the other observations'"
    camera = solution.cameras.get(observation.serial)
    cube = solution.cube_poses.get(observation.position)
    if camera is None or cube is None:
        return OutlierObservation(observation.serial, observation.position, reason, float("nan"), float("nan"))
    symmetry = np.eye(4)
    symmetry[:3, :3] = cube_rotations()[symmetries[(observation.serial, observation.position)]]
    own = camera.T_reference_from_camera @ observation.camera_from_cube @ symmetry
    distance_mm = float(np.linalg.norm(own[:3, 3] - cube[:3, 3]) * M_TO_MM)
    angle_deg = float(np.degrees(np.arccos(np.clip((np.trace(own[:3, :3].T @ cube[:3, :3]) - 1) / 2, -1.0, 1.0))))
    return OutlierObservation(observation.serial, observation.position, reason, distance_mm, angle_deg)

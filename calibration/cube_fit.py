"""The cube model (paper, section 3.4, regression): three exactly orthogonal faces of known size.

The three extracted planes give a first rotation (the nearest rotation to their normals, ordered
right-handed) and a first centre (each face plane lies half an edge from the centre). A small
robust least-squares problem over the rotation vector and the centre then minimises every face
point's distance to its model face plane, ``n_k . x = n_k . c + edge / 2``. Points that the fitted
model says cannot be on the cube (too far from their face plane, or outside the face: the tripod's
rod and column touch the cube and pass the colour and depth tests) are dropped and the model is
fitted once more.

The face order follows ``CubeObservation``: the visible faces are the cube's +x, +y, +z faces.
Which physical face gets which label is arbitrary up to the cube's symmetries; here +z is the
face whose normal is most nearly along the camera's vertical image axis (usually the top or
bottom face), and +x, +y are the other two in the order that makes the frame right-handed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.faces import FaceExtraction, PlaneFit, fit_plane
from calibration.observation import CUBE_EDGE_M, FACE_NORMALS_CUBE, CubeObservation, FacePlane, RejectedObservation
from calibration.transforms import apply_transform, make_transform

VISIBLE_FACES = 3  # a camera sees at most three faces of a cube, and needs all three
CAMERA_VERTICAL = np.array([0.0, 1.0, 0.0])  # image rows run along the camera's y axis
SMALL_ANGLE_RAD = 1e-8  # below this the left Jacobian's series is exact to double precision
ROBUST_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")  # what scipy's least_squares offers


@dataclass(frozen=True, slots=True)
class CubeFitParams:
    """Acceptance thresholds and solver settings of the cube fit; metres, degrees where named."""

    min_points: int = 1500  # fewer face points than this is a cube too far away or mostly hidden
    min_face_points: int = 150  # a face with fewer points is not counted as visible
    max_orthogonality_error_deg: float = 10.0  # unconstrained planes further than this from 90 deg: not a cube
    robust_loss: str = "soft_l1"  # scipy least_squares loss; linear near zero, L1 beyond robust_scale_m
    robust_scale_m: float = 0.002  # ~ D4xx depth noise at 1-1.5 m
    max_solver_evaluations: int = 100  # the problem has 6 unknowns and starts near the optimum
    outlier_distance_m: float = 0.008  # beyond this from its model face plane a point is not cube surface
    extent_margin_m: float = 0.005  # how far outside the face's square a point may lie (edge blur, noise)
    max_rms_m: float = 0.006  # a cube model this far from its points is the wrong object or a bad depth map
    quality_rms_m: float = 0.003  # point-to-model RMS at which the residual term of quality halves
    quality_face_points: int = 1000  # per-face point count above which more points do not add quality

    def __post_init__(self) -> None:
        if self.min_points < 1 or self.min_face_points < 1:
            raise CalibrationError("cube fit: min_points and min_face_points must be >= 1")
        for name in ("robust_scale_m", "outlier_distance_m", "max_rms_m", "quality_rms_m"):
            if not getattr(self, name) > 0:
                raise CalibrationError(f"cube fit: {name}={getattr(self, name)} must be > 0")
        if self.robust_loss not in ROBUST_LOSSES:
            raise CalibrationError(
                f"cube fit: robust_loss={self.robust_loss!r} is not one of {', '.join(ROBUST_LOSSES)}"
            )
        if not 0 < self.max_orthogonality_error_deg < 45:
            raise CalibrationError(f"cube fit: max_orthogonality_error_deg={self.max_orthogonality_error_deg}")


@dataclass(frozen=True, slots=True, eq=False)
class CubeFitReport:
    """A cube fit with what it did: the ``result``, the face points dropped as not-on-the-cube
    (tripod, flying pixels), and the worst angle error in degrees of the unconstrained planes."""

    result: CubeObservation | RejectedObservation
    outliers_removed: int
    orthogonality_error_deg: float


def order_right_handed(planes: Sequence[PlaneFit]) -> tuple[PlaneFit, PlaneFit, PlaneFit]:
    """Three planes as the cube's (+x, +y, +z) faces: +z most along the camera's vertical, then
    +x, +y so that ``n_x x n_y`` points along ``n_z``."""
    if len(planes) != VISIBLE_FACES:
        raise CalibrationError(f"cube fit: need {VISIBLE_FACES} planes, got {len(planes)}")
    vertical = int(np.argmax([abs(plane.normal @ CAMERA_VERTICAL) for plane in planes]))
    first, second = (plane for k, plane in enumerate(planes) if k != vertical)
    top = planes[vertical]
    if np.cross(first.normal, second.normal) @ top.normal < 0:
        first, second = second, first
    return first, second, top


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest to ``matrix`` (3, 3) in the Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def orthogonality_error_deg(normals: np.ndarray) -> tuple[float, float]:
    """Worst deviation from 90 deg among pairs of normals (K, 3), and that pair's angle, in degrees."""
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    rows, cols = np.triu_indices(len(normals), k=1)
    angles = np.degrees(np.arccos(cosines[rows, cols]))
    worst = int(np.argmax(np.abs(angles - 90.0)))
    return float(abs(angles[worst] - 90.0)), float(angles[worst])


def _initial_pose(faces: tuple[PlaneFit, PlaneFit, PlaneFit], edge_m: float) -> tuple[np.ndarray, np.ndarray]:
    rotation = nearest_rotation(np.column_stack([face.normal for face in faces]))
    # Face k's plane is n_k . x = n_k . c + edge / 2 and n_k . x = n_k . centroid_k, so R^T c = d - edge / 2.
    offsets = np.array([face.normal @ face.centroid for face in faces])
    return rotation, rotation @ (offsets - edge_m / 2)


def _face_residuals(points: np.ndarray, normal: np.ndarray, centre: np.ndarray, edge_m: float) -> np.ndarray:
    """Signed distances (M,) of points (M, 3) to the model face plane ``normal . x = normal . centre + edge / 2``."""
    return (points - centre) @ normal - edge_m / 2


def _residuals(points: Sequence[np.ndarray], rotation: np.ndarray, centre: np.ndarray, edge_m: float) -> np.ndarray:
    """Signed distances of each face's points to its model face plane, faces concatenated."""
    return np.concatenate([_face_residuals(face, rotation[:, k], centre, edge_m) for k, face in enumerate(points)])


def _skew(vector: np.ndarray) -> np.ndarray:
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian (3, 3): ``exp(w + dw) ~ exp(J dw) exp(w)`` for a rotation vector ``w``."""
    angle = float(np.linalg.norm(rotvec))
    skew = _skew(rotvec)
    if angle < SMALL_ANGLE_RAD:
        return np.eye(3) + skew / 2
    return np.eye(3) + (1 - np.cos(angle)) / angle**2 * skew + (angle - np.sin(angle)) / angle**3 * skew @ skew


def _jacobian(points: Sequence[np.ndarray], rotvec: np.ndarray, rotation: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Analytic Jacobian (N, 6) of :func:`_residuals` with respect to (rotation vector, centre).

    With ``R = exp(w) R0`` the face normal ``n = R e_k`` moves as ``dn = -[n]x J_l(w) dw``, so
    ``d r / d w = (n x (p - c))^T J_l(w)`` and ``d r / d c = -n^T``.
    """
    left = _left_jacobian(rotvec)
    blocks = []
    for k, face in enumerate(points):
        normal = rotation[:, k]
        blocks.append(np.hstack([np.cross(normal, face - centre) @ left, np.broadcast_to(-normal, face.shape)]))
    return np.vstack(blocks)


def _solve(
    points: Sequence[np.ndarray], rotation: np.ndarray, centre: np.ndarray, edge_m: float, params: CubeFitParams
) -> tuple[np.ndarray, np.ndarray]:
    """Robust least squares over a rotation-vector correction ``w`` of ``rotation`` (R = exp(w) R0) and the centre."""

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return Rotation.from_rotvec(x[:3]).as_matrix() @ rotation, x[3:]

    solution = least_squares(
        lambda x: _residuals(points, *unpack(x), edge_m),
        np.concatenate([np.zeros(3), centre]),
        jac=lambda x: _jacobian(points, x[:3], *unpack(x)),
        loss=params.robust_loss,
        f_scale=params.robust_scale_m,
        max_nfev=params.max_solver_evaluations,
        # LSMR instead of the dense SVD: a tall (N, 6) SVD can stall for tens of ms in threaded LAPACK.
        tr_solver="lsmr",
    )
    return unpack(solution.x)


def _on_cube(
    points: np.ndarray, face: int, rotation: np.ndarray, centre: np.ndarray, edge_m: float, params: CubeFitParams
) -> np.ndarray:
    """Which points (M,) of face ``face`` the model allows: near the face plane and inside its square."""
    local = (points - centre) @ rotation  # cube-frame coordinates
    others = [axis for axis in range(3) if axis != face]
    near = np.abs(local[:, face] - edge_m / 2) <= params.outlier_distance_m
    inside = np.all(np.abs(local[:, others]) <= edge_m / 2 + params.extent_margin_m, axis=1)
    return near & inside


def _quality(rms_m: float, orthogonality_deg: float, face_counts: Sequence[int], params: CubeFitParams) -> float:
    """Product of three terms in [0, 1]: residual, orthogonality of the free planes, point support."""
    residual = 1.0 / (1.0 + (rms_m / params.quality_rms_m) ** 2)
    orthogonality = max(0.0, 1.0 - orthogonality_deg / params.max_orthogonality_error_deg)
    support = min(1.0, min(face_counts) / params.quality_face_points)
    return float(residual * orthogonality * support)


def _visible_faces_reason(count: int) -> str:
    if count == 0:
        return "no cube faces found"
    return f"only {count} face{'s' if count != 1 else ''} visible"


def fit_cube_report(
    faces: FaceExtraction | Sequence[PlaneFit],
    serial: str,
    position: str,
    edge_m: float = CUBE_EDGE_M,
    params: CubeFitParams | None = None,
) -> CubeFitReport:
    """Fit the orthogonal cube model to extracted faces; see :func:`fit_cube`."""
    params = params or CubeFitParams()
    planes = faces.planes if isinstance(faces, FaceExtraction) else tuple(faces)
    if not edge_m > 0:
        raise CalibrationError(f"cube fit: edge_m={edge_m} must be > 0")

    def reject(reason: str, removed: int = 0, orthogonality: float = float("nan")) -> CubeFitReport:
        return CubeFitReport(RejectedObservation(serial, position, reason), removed, orthogonality)

    total = sum(len(plane.points) for plane in planes)
    if total < params.min_points:
        return reject(f"too few cube points ({total} < {params.min_points})")
    visible = [plane for plane in planes if len(plane.points) >= params.min_face_points]
    if len(visible) < VISIBLE_FACES:
        return reject(_visible_faces_reason(len(visible)))
    ordered = order_right_handed(visible[:VISIBLE_FACES])
    initial_error, initial_angle = orthogonality_error_deg(np.array([face.normal for face in ordered]))
    initially_skewed = initial_error > params.max_orthogonality_error_deg
    not_orthogonal = f"faces not orthogonal (angle {initial_angle:.1f} deg)"

    # Fit, drop what the model rules out (tripod, flying pixels), refit once.
    face_points = [face.points for face in ordered]
    rotation, centre = _solve(face_points, *_initial_pose(ordered, edge_m), edge_m, params)
    kept = [points[_on_cube(points, k, rotation, centre, edge_m, params)] for k, points in enumerate(face_points)]
    removed = total - sum(len(points) for points in kept)
    supported = sum(len(points) >= params.min_face_points for points in kept)
    if supported < VISIBLE_FACES:
        return reject(not_orthogonal if initially_skewed else _visible_faces_reason(supported), removed, initial_error)
    if removed:
        rotation, centre = _solve(kept, rotation, centre, edge_m, params)

    # Orthogonality is judged on the free planes of the points the model kept: a rod lying along
    # a face tilts that face's first plane, and is gone now.
    orthogonality, angle = orthogonality_error_deg(np.array([fit_plane(points).normal for points in kept]))
    if orthogonality > params.max_orthogonality_error_deg:
        reason = not_orthogonal if initially_skewed else f"faces not orthogonal (angle {angle:.1f} deg)"
        return reject(reason, removed, orthogonality)
    residuals = [_face_residuals(points, rotation[:, k], centre, edge_m) for k, points in enumerate(kept)]
    rms = float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))
    if rms > params.max_rms_m:
        return reject(f"fit residual too large ({rms * 1e3:.1f} mm)", removed, orthogonality)
    faces_fitted = tuple(
        FacePlane(rotation[:, k].copy(), points.mean(axis=0), points, float(np.sqrt(np.mean(r**2))))
        for k, (points, r) in enumerate(zip(kept, residuals, strict=True))
    )
    observation = CubeObservation(
        serial=serial,
        position=position,
        camera_from_cube=make_transform(rotation, centre),
        faces=(faces_fitted[0], faces_fitted[1], faces_fitted[2]),
        edge_m=edge_m,
        rms_m=rms,
        quality=_quality(rms, orthogonality, [len(points) for points in kept], params),
    )
    return CubeFitReport(observation, removed, orthogonality)


def fit_cube(
    faces: FaceExtraction | Sequence[PlaneFit],
    serial: str,
    position: str,
    edge_m: float = CUBE_EDGE_M,
    params: CubeFitParams | None = None,
) -> CubeObservation | RejectedObservation:
    """Fit a cube of edge ``edge_m`` metres with exactly orthogonal faces to three extracted planes.

    Returns the :class:`CubeObservation` (``camera_from_cube`` (4, 4), faces +x, +y, +z with the
    model normals, observed centroids (3,) and points (M, 3) metres, point-to-model RMS) or a
    :class:`RejectedObservation` whose reason a user can act on ("too few cube points (812 <
    1500)", "only 2 faces visible", "faces not orthogonal (angle 71.3 deg)", "fit residual too
    large (9.2 mm)").
    """
    return fit_cube_report(faces, serial, position, edge_m, params).result


def sample_visible_faces(
    rng: np.random.Generator,
    camera_from_cube: np.ndarray,
    n_points: int,
    noise_m: float = 0.0,
    edge_m: float = CUBE_EDGE_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded synthetic cube surface as a depth camera at the origin sees it, for tests and benches.

    Samples ``n_points`` in total uniformly over the faces facing the camera (at face centres;
    faces seen more obliquely get proportionally fewer points, like pixels), adds Gaussian noise of
    ``noise_m`` metres along each point's viewing ray (depth noise). Returns points (N, 3) metres,
    exact outward normals (N, 3) and the face index (N,) into ``FACE_NORMALS_CUBE``.
    """
    rotation, centre = camera_from_cube[:3, :3], camera_from_cube[:3, 3]
    normals = FACE_NORMALS_CUBE @ rotation.T
    face_centres = apply_transform(camera_from_cube, FACE_NORMALS_CUBE * edge_m / 2)
    facing = np.einsum("ij,ij->i", normals, -face_centres) / np.linalg.norm(face_centres, axis=1)
    weights = np.where(face_centres[:, 2] > 0, np.clip(facing, 0.0, None), 0.0)  # nothing behind the camera
    if not weights.any():
        raise CalibrationError("sample visible faces: the camera sees no face of the cube")
    faces = rng.choice(len(weights), size=n_points, p=weights / weights.sum())
    local = rng.uniform(-edge_m / 2, edge_m / 2, size=(n_points, 3))
    axes = np.abs(FACE_NORMALS_CUBE).argmax(axis=1)
    local[np.arange(n_points), axes[faces]] = FACE_NORMALS_CUBE[faces, axes[faces]] * edge_m / 2
    points = local @ rotation.T + centre
    rays = points / np.linalg.norm(points, axis=1, keepdims=True)
    points = points + rays * rng.normal(0.0, noise_m, size=(n_points, 1))
    return points, normals[faces], faces

"""The cube model (paper, section 3.4, regression): exactly orthogonal faces of known size.

The extracted planes give a first rotation (the nearest rotation to their normals, ordered
right-handed) and a first centre (each face plane lies half an edge from the centre). A small
robust least-squares problem over the rotation vector and the centre then minimises every face
point's distance to its model face plane, ``n_k . x = n_k . c + edge / 2``. Points that the fitted
model says cannot be on the cube (too far from their face plane, or outside the face: the tripod's
rod and column touch the cube and pass the colour and depth tests) are dropped and the model is
fitted once more.

The face order follows ``CubeObservation``: the visible faces are the cube's +x, +y, +z faces,
the first as many as were seen. Which physical face gets which label is arbitrary up to the
cube's symmetries; with three faces +z is the face whose normal is most nearly along the camera's
vertical image axis (usually the top or bottom face), and +x, +y are the other two in the order
that makes the frame right-handed; with two, +z (their shared edge) points up the image.

Partial views (a camera level with the cube sees two side faces; an occluder may leave one).
Two orthogonal planes fix the rotation and the centre across their shared edge; the planes say
nothing about where along that edge the cube sits. Both faces are ``edge_m`` squares that end
where the cube ends, at its silhouette against the background, and segmentation takes the same
few pixels off both ends (its border erosion and the depth-edge pixel: ``outline_inset_px``), so
the points' extent along the edge is centred on the cube's centre: the midpoint of the trimmed
extent (the same share trimmed at both ends keeps the midpoint of any distribution symmetric
about the centre) gives that component. Where the camera looks a little up or down at the cube,
the end face it faces is a thin band of valid depth, the side faces run on to that edge, and only
the other end is a silhouette: each end's own loss in pixels (the focal length gives a pixel's
size there) is put back first. Its 1-sigma is a third of the mean point spacing (which end pixel
survives erosion), the ends' insets' own uncertainty where they differ, and any shortfall of the
extent that the insets do not explain; a shortfall of more than ``outline_cut_spacings`` point
spacings means something in front (an occluder, the image border) cut the outline, and the
component is left unmeasured (sigma inf). Measured on the virtual booth (``partial_views`` and a
level booth at quick size, 56 two-face views): 0.36 mm RMS along the edge level with the cube,
0.84 mm RMS (at most 2.4) with the bottom face at a grazing angle (8 mm before the ends' insets),
sigma 1.5 and 2.1-2.8 mm. One plane fixes its
normal and the centre's distance along it; the rest of a one-face pose comes from the face's
outline (the rotation about the normal that makes its trimmed bounding box smallest, the box's
centre) as a rough placeholder only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.faces import FaceExtraction, PlaneFit, fit_plane
from calibration.observation import (
    CUBE_EDGE_M,
    FACE_NORMALS_CUBE,
    MAX_VISIBLE_FACES,
    CubeObservation,
    FacePlane,
    RejectedObservation,
)
from calibration.transforms import apply_transform, make_transform

VISIBLE_FACES = MAX_VISIBLE_FACES  # a camera sees at most three faces of a cube
CAMERA_VERTICAL = np.array([0.0, 1.0, 0.0])  # image rows run along the camera's y axis
SMALL_ANGLE_RAD = 1e-8  # below this the left Jacobian's series is exact to double precision
ROBUST_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")  # what scipy's least_squares offers
OUTLINE_ANGLES = 90  # one-degree steps over the quarter turn that tells a square's orientation
OUTLINE_SPACING_SIGMAS = 3.0  # the outline's midpoint is known to a third of a point spacing (see _outline_along_edge)
OUTLINE_END_SHARE = 0.05  # the points within this share of either end of an outline give that end's depth
MIN_STRETCH_SINE = 0.2  # an edge within 12 deg of the ray is a face seen edge-on: no outline to speak of
OUTLINE_BAND_PX = 6.0  # an end face this much wider than the inset has valid depth all along the edge
SILHOUETTE_EXTRA_PX = 1.0  # a silhouette's mixed and flying pixels beyond the segmentation's inset
SILHOUETTE_SIGMA_PX = 1.0
CONVEX_SIGMA_PX = 0.5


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
    min_visible_faces: int = 1  # fewer faces than this is a rejection; 3 restores the paper's rule
    outline_trim: float = 0.01  # share of a face's points trimmed at each end of its outline (stray edge points)
    # Pixels a face loses at each end of its outline: segmentation's border erosion (2 px) and the
    # depth-edge pixel (see ``calibration.features``, which sets it from the segmentation).
    outline_inset_px: float = 3.0
    # Where a side face meets a face seen at a grazing angle there is no silhouette to erode: only
    # the points whose normals blend across the edge go (measured 0.3 px; a silhouette end: 2.7).
    convex_inset_px: float = 0.5
    # An extent shorter than the edge by this many point spacings more than the insets explain was
    # cut off by something in front (or the image border).
    outline_cut_spacings: float = 4.0

    def __post_init__(self) -> None:
        if self.min_points < 1 or self.min_face_points < 1:
            raise CalibrationError("cube fit: min_points and min_face_points must be >= 1")
        for name in ("robust_scale_m", "outlier_distance_m", "max_rms_m", "quality_rms_m", "outline_cut_spacings"):
            if not getattr(self, name) > 0:
                raise CalibrationError(f"cube fit: {name}={getattr(self, name)} must be > 0")
        if self.robust_loss not in ROBUST_LOSSES:
            raise CalibrationError(
                f"cube fit: robust_loss={self.robust_loss!r} is not one of {', '.join(ROBUST_LOSSES)}"
            )
        if not 0 < self.max_orthogonality_error_deg < 45:
            raise CalibrationError(f"cube fit: max_orthogonality_error_deg={self.max_orthogonality_error_deg}")
        if not 1 <= self.min_visible_faces <= VISIBLE_FACES:
            raise CalibrationError(f"cube fit: min_visible_faces={self.min_visible_faces} must be 1, 2 or 3")
        if not 0 <= self.outline_trim < 0.25:
            raise CalibrationError(f"cube fit: outline_trim={self.outline_trim} must be in [0, 0.25)")
        if not (self.outline_inset_px >= 0 and self.convex_inset_px >= 0):
            raise CalibrationError(
                f"cube fit: outline_inset_px={self.outline_inset_px} and convex_inset_px={self.convex_inset_px} "
                "must be >= 0"
            )


@dataclass(frozen=True, slots=True, eq=False)
class CubeFitReport:
    """A cube fit with what it did: the ``result``, the face points dropped as not-on-the-cube
    (tripod, flying pixels), and the worst angle error in degrees of the unconstrained planes
    (nan with one face)."""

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


def order_faces(planes: Sequence[PlaneFit]) -> tuple[PlaneFit, ...]:
    """One to three planes as the cube's first faces (+x, +y, +z): three as
    :func:`order_right_handed`; two so that their shared edge ``n_x x n_y`` (+z) points up the
    image (against the camera's y axis); one as it is."""
    if len(planes) == VISIBLE_FACES:
        return order_right_handed(planes)
    if len(planes) == VISIBLE_FACES - 1:
        first, second = planes
        if np.cross(first.normal, second.normal) @ CAMERA_VERTICAL > 0:
            first, second = second, first
        return first, second
    if len(planes) == 1:
        return (planes[0],)
    raise CalibrationError(f"cube fit: need 1 to {VISIBLE_FACES} planes, got {len(planes)}")


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest to ``matrix`` (3, 3) in the Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def orthogonality_error_deg(normals: np.ndarray) -> tuple[float, float]:
    """Worst deviation from 90 deg among pairs of normals (K, 3), and that pair's angle, in degrees;
    nan for a single normal."""
    if len(normals) < 2:
        return float("nan"), float("nan")
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    rows, cols = np.triu_indices(len(normals), k=1)
    angles = np.degrees(np.arccos(cosines[rows, cols]))
    worst = int(np.argmax(np.abs(angles - 90.0)))
    return float(abs(angles[worst] - 90.0)), float(angles[worst])


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _rotation_from_normals(normals: Sequence[np.ndarray]) -> np.ndarray:
    """The rotation (3, 3) whose first columns are nearest the given face normals (1 to 3)."""
    if len(normals) == VISIBLE_FACES:
        return nearest_rotation(np.column_stack(normals))
    if len(normals) == VISIBLE_FACES - 1:
        return nearest_rotation(np.column_stack([*normals, _unit(np.cross(*normals))]))
    # One face: its in-plane axes start from the image's horizontal; the outline turns them.
    x = _unit(normals[0])
    y = np.cross(x, CAMERA_VERTICAL)
    y = _unit(y if np.linalg.norm(y) > SMALL_ANGLE_RAD else np.cross(x, [1.0, 0.0, 0.0]))
    return np.column_stack([x, y, np.cross(x, y)])


def _initial_pose(faces: Sequence[PlaneFit], edge_m: float) -> tuple[np.ndarray, np.ndarray]:
    rotation = _rotation_from_normals([face.normal for face in faces])
    # Face k's plane is n_k . x = n_k . c + edge / 2 and n_k . x = n_k . centroid_k, so (R^T c)_k = d_k - edge / 2.
    # Along the axes no face fixes, start at the faces' mean centroid (the outline refines it).
    local = np.mean([face.centroid for face in faces], axis=0) @ rotation
    for k, face in enumerate(faces):
        local[k] = face.normal @ face.centroid - edge_m / 2
    return rotation, rotation @ local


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
    """Robust least squares over a rotation-vector correction ``w`` of ``rotation`` (R = exp(w) R0) and the centre.

    With fewer than three faces the planes leave some directions free (the Jacobian has a null
    space); LSMR's steps have no component there, so those stay where they started.
    """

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


def _trimmed_span(values: np.ndarray, trim: float) -> tuple[float, float]:
    """Midpoint and length of the range of ``values`` (M,) with ``trim`` of them cut at each end,
    the length scaled back to the whole range (exact for evenly spread values)."""
    low, high = np.quantile(values, [trim, 1.0 - trim])
    return float((low + high) / 2), float((high - low) / (1.0 - 2.0 * trim))


def _end_inset(band_px: float, params: CubeFitParams) -> tuple[float, float]:
    """Pixels an outline end loses, and their uncertainty, given the width in pixels of the end's
    own face as the camera sees it (0 when it faces away).

    Segmentation takes ``outline_inset_px`` (its erosion and the depth-edge pixel) off the mask's
    border, and a silhouette's mixed and flying pixels take about ``SILHOUETTE_EXTRA_PX`` more
    (measured 4 px in all on the virtual booth level with the cube, 5.5 looking up at it; the
    sensor's edge behaviour decides: give or take ``SILHOUETTE_SIGMA_PX``). An end face turned
    towards the camera is a band beyond the side faces' end: narrower than the inset it is all
    eroded or mixed depth and the end is still a silhouette; wider by ``OUTLINE_BAND_PX`` its
    pixels are valid depth, the mask's border moves out to its far edge, and the side faces run
    on to the convex edge they share with it, losing only ``convex_inset_px`` (points whose
    normals blend across the edge; measured 0.3-0.5). Between, anything in that range, uniformly.
    """
    silhouette, convex = params.outline_inset_px + SILHOUETTE_EXTRA_PX, params.convex_inset_px
    if band_px <= params.outline_inset_px:
        return silhouette, SILHOUETTE_SIGMA_PX
    if band_px >= params.outline_inset_px + OUTLINE_BAND_PX:
        return convex, CONVEX_SIGMA_PX
    share = (band_px - params.outline_inset_px) / OUTLINE_BAND_PX
    return silhouette + share * (convex - silhouette), float(
        np.hypot(SILHOUETTE_SIGMA_PX, (silhouette - convex) / np.sqrt(12.0))
    )


def _pixel_along(point: np.ndarray, axis: np.ndarray, focal_px: float | None, spacing: float, depth: float) -> float:
    """The length in metres along ``axis`` (3,) that one depth pixel covers at ``point`` (3,): its
    depth over the focal length, stretched as the axis turns towards the ray. Without a focal
    length, the cloud's point spacing grown with depth (a cloud sampled one point per pixel)."""
    if focal_px is None:
        return spacing * float(point[2]) / depth
    ray = point / np.linalg.norm(point)
    stretch = max(float(np.linalg.norm(np.cross(axis, ray))), MIN_STRETCH_SINE)
    return float(point[2]) / focal_px / stretch


def _outline_along_edge(
    points: Sequence[np.ndarray],
    rotation: np.ndarray,
    centre: np.ndarray,
    edge_m: float,
    params: CubeFitParams,
    focal_px: float | None = None,
) -> tuple[np.ndarray, float]:
    """Two faces: the centre (3,) moved along their shared edge (+z) to the middle of their
    outline, and that component's 1-sigma in metres (inf when the outline is cut off).

    Each face's trimmed extent along the edge, with each end's inset (:func:`_end_inset`, in
    pixels at that end: :func:`_pixel_along`, with the depth camera's ``focal_px``) put back, is
    centred on the cube's centre. The sigma: a third of the mean point spacing (which pixel at
    either end survives erosion: each end is uniform over one spacing, so the midpoint's sigma is
    a fifth of it; a third leaves room for the ends' spacings differing); where the two ends'
    insets differ, their own uncertainty too (alike, they cancel in the midpoint); and any
    shortfall of the extent the insets do not explain (shared unequally between the ends: at
    worst uniformly).
    """
    axis = rotation[:, 2]
    midpoints, lengths, spacings, counts, end_sigmas = [], [], [], [], []
    for k, face in enumerate(points):
        local = (face - centre) @ rotation
        along = local[:, 2]
        midpoint, length = _trimmed_span(along, params.outline_trim)
        _, width = _trimmed_span(local[:, 1 - k], params.outline_trim)  # the face's other in-plane axis
        spacing = np.sqrt(max(length * width, 0.0) / len(face))
        low, high = np.quantile(along, [OUTLINE_END_SHARE, 1.0 - OUTLINE_END_SHARE])
        losses, sigmas = [], []
        for sign, near in ((-1.0, along <= low), (1.0, along >= high)):
            pixel = _pixel_along(face[near].mean(axis=0), axis, focal_px, spacing, face[:, 2].mean())
            normal = sign * axis
            face_centre = centre + normal * edge_m / 2
            cosine = max(0.0, float(-face_centre @ normal / np.linalg.norm(face_centre)))
            inset, inset_sigma = _end_inset(edge_m * cosine / pixel, params)
            losses.append(inset * pixel)
            sigmas.append(inset_sigma * pixel)
        midpoints.append(midpoint - (losses[0] - losses[1]) / 2)
        lengths.append(length + sum(losses))
        spacings.append(spacing)
        counts.append(len(face))
        end_sigmas.append(np.hypot(*sigmas) / 2 if not np.isclose(losses[0], losses[1], rtol=0.2) else 0.0)
    weights = np.array(counts, dtype=np.float64) / sum(counts)
    moved = centre + float(weights @ midpoints) * axis
    spacing = float(weights @ spacings)
    unexplained = max(0.0, edge_m - min(lengths))
    if unexplained > params.outline_cut_spacings * spacing:
        return moved, float("inf")
    uneven = float(weights @ end_sigmas)
    return moved, float(np.linalg.norm([spacing / OUTLINE_SPACING_SIGMAS, uneven, unexplained / np.sqrt(12.0)]))


def _outline_of_face(
    points: np.ndarray, rotation: np.ndarray, centre: np.ndarray, trim: float
) -> tuple[np.ndarray, np.ndarray]:
    """One face: the rotation turned about its normal (+x) to the square's orientation (the
    smallest trimmed bounding box) and the centre moved to the box's middle."""
    local = (points - centre) @ rotation[:, 1:]  # in-plane coordinates (M, 2)
    angles = np.radians(np.arange(OUTLINE_ANGLES))
    directions = np.stack([np.cos(angles), np.sin(angles)])  # (2, A); the box's other side is a quarter turn on
    along, across = local @ directions, local @ np.stack([-directions[1], directions[0]])
    low, high = np.quantile(np.stack([along, across]), [trim, 1.0 - trim], axis=1)  # (2, 2, A)
    best = angles[int(np.argmin(np.prod(high - low, axis=0)))]
    rotation = Rotation.from_rotvec(rotation[:, 0] * best).as_matrix() @ rotation
    local = (points - centre) @ rotation[:, 1:]
    middle = np.array([_trimmed_span(local[:, j], trim)[0] for j in range(2)])
    return rotation, centre + rotation[:, 1:] @ middle


def _outline(
    points: Sequence[np.ndarray],
    rotation: np.ndarray,
    centre: np.ndarray,
    edge_m: float,
    params: CubeFitParams,
    focal_px: float | None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """The pose's components no plane fixes, from the faces' outline, and the edge-centre sigma."""
    if len(points) == VISIBLE_FACES:
        return rotation, centre, 0.0
    if len(points) == VISIBLE_FACES - 1:
        centre, sigma = _outline_along_edge(points, rotation, centre, edge_m, params, focal_px)
        return rotation, centre, sigma
    rotation, centre = _outline_of_face(points[0], rotation, centre, params.outline_trim)
    return rotation, centre, float("inf")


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
    """Product of four terms in [0, 1]: residual, orthogonality of the free planes, point support
    and the share of the three faces seen."""
    residual = 1.0 / (1.0 + (rms_m / params.quality_rms_m) ** 2)
    orthogonality = 1.0 if np.isnan(orthogonality_deg) else max(
        0.0, 1.0 - orthogonality_deg / params.max_orthogonality_error_deg
    )
    support = min(1.0, min(face_counts) / params.quality_face_points)
    return float(residual * orthogonality * support * len(face_counts) / VISIBLE_FACES)


def _visible_faces_reason(count: int, params: CubeFitParams) -> str:
    if count == 0:
        return f"no cube faces found (none with {params.min_face_points} points or more)"
    return f"only {count} face{'s' if count != 1 else ''} visible (need {params.min_visible_faces})"


def fit_cube_report(
    faces: FaceExtraction | Sequence[PlaneFit],
    serial: str,
    position: str,
    edge_m: float = CUBE_EDGE_M,
    params: CubeFitParams | None = None,
    focal_px: float | None = None,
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
    visible = [plane for plane in planes if len(plane.points) >= params.min_face_points][:VISIBLE_FACES]
    if len(visible) < params.min_visible_faces or not visible:
        return reject(_visible_faces_reason(len(visible), params))
    ordered = order_faces(visible)
    initial_error, initial_angle = orthogonality_error_deg(np.array([face.normal for face in ordered]))
    initially_skewed = initial_error > params.max_orthogonality_error_deg
    not_orthogonal = f"faces not orthogonal (angle {initial_angle:.1f} deg)"
    if initially_skewed and len(ordered) < VISIBLE_FACES:
        return reject(not_orthogonal, 0, initial_error)  # no third face to say which of them is wrong

    # Fit, place the components no plane fixes by the outline, drop what the model rules out
    # (tripod, flying pixels), refit once.
    face_points = [face.points for face in ordered]
    rotation, centre = _solve(face_points, *_initial_pose(ordered, edge_m), edge_m, params)
    rotation, centre, _ = _outline(face_points, rotation, centre, edge_m, params, focal_px)
    kept = [points[_on_cube(points, k, rotation, centre, edge_m, params)] for k, points in enumerate(face_points)]
    removed = total - sum(len(points) for points in kept)
    supported = sum(len(points) >= params.min_face_points for points in kept)
    if supported < len(ordered):
        return reject(not_orthogonal if initially_skewed else _visible_faces_reason(supported, params), removed,
                      initial_error)
    if removed:
        rotation, centre = _solve(kept, rotation, centre, edge_m, params)
    rotation, centre, edge_sigma = _outline(kept, rotation, centre, edge_m, params, focal_px)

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
        faces=faces_fitted,
        edge_m=edge_m,
        rms_m=rms,
        quality=_quality(rms, orthogonality, [len(points) for points in kept], params),
        edge_centre_sigma_m=edge_sigma,
    )
    return CubeFitReport(observation, removed, orthogonality)


def fit_cube(
    faces: FaceExtraction | Sequence[PlaneFit],
    serial: str,
    position: str,
    edge_m: float = CUBE_EDGE_M,
    params: CubeFitParams | None = None,
    focal_px: float | None = None,
) -> CubeObservation | RejectedObservation:
    """Fit a cube of edge ``edge_m`` metres with exactly orthogonal faces to one to three extracted planes.

    Returns the :class:`CubeObservation` (``camera_from_cube`` (4, 4), faces +x, +y, +z (the first
    as many as were seen) with the model normals, observed centroids (3,) and points (M, 3)
    metres, point-to-model RMS; with two faces ``edge_centre_sigma_m`` from the outline, see the
    module docstring) or a :class:`RejectedObservation` whose reason a user can act on ("too few
    cube points (812 < 1500)", "no cube faces found (none with 150 points or more)", "faces not
    orthogonal (angle 71.3 deg)", "fit residual too large (9.2 mm)"). ``focal_px``: the depth
    camera's focal length in pixels, for the outline of a two-face view (the pixels segmentation
    takes off its ends); without, the cloud's point spacing stands for a pixel.
    """
    return fit_cube_report(faces, serial, position, edge_m, params, focal_px).result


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

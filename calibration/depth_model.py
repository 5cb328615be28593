"""Per-camera depth self-calibration: a depth scale and a smooth multiplicative field over the image.

A camera's corrected point is ``p * scale * (1 + field(u, v))`` along its ray, where ``p`` (metres,
depth frame) is the point as feature extraction measured it (recorded depth times booth.toml's
fixed factor) and ``(u, v)`` is its depth pixel normalised to [0, 1] over the image
(``column / (width - 1)``, ``row / (height - 1)``). The field is a low-order cosine series,
``sum c_ij cos(i pi u) cos(j pi v)`` over ``0 <= i, j <= order`` without the constant term: every
term has zero mean over the image, so the mean error is the scale and the two stay apart. Real D4xx
depth is not flat in just this way (a smooth error of about 0.1 % of depth), and even a small field
tilts what a camera sees like a rotation of the camera (DESIGN.md section 6).

Scaling a point along its ray does not move its pixel, so the pixel of a (scaled) face point is
simply its projection with the depth intrinsics.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import numpy as np

from calibration.camera_model import Intrinsics, project
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation, FacePlane
from calibration.transforms import make_transform

FIELD_MODEL = "cosine"  # the field's family as the extrinsics document names it
FORMULA = "depth_true = depth_recorded * booth_toml_factor * scale * (1 + sum c_ij cos(i pi u) cos(j pi v))"
DEFAULT_FIELD_ORDER = 2  # highest cosine order: a bowl or saddle across the image, nothing finer
SMALL_ROTATION_RAD = 1e-12  # below this exp(w) = I + [w]x to double precision
REFIT_ITERATIONS = 2  # Gauss-Newton steps of the per-observation cube refit: it starts within ~1 mm, 0.1 deg
POSE_ENTRIES = 6  # a refit step's unknowns: rotation vector (rad), then the centre's shift (m)
# cos(i pi u) over [0, 1] has mean square 1 for i = 0 and 1/2 otherwise, and distinct terms are
# orthogonal, so the field's RMS over the image follows from its coefficients alone.
_MEAN_SQUARE_ZERO, _MEAN_SQUARE_HIGHER = 1.0, 0.5


@cache
def field_terms(order: int = DEFAULT_FIELD_ORDER) -> tuple[tuple[int, int], ...]:
    """The ``(i, j)`` cosine orders of the field's terms, constant term excluded, row-major."""
    if order < 1:
        raise CalibrationError(f"depth field order must be >= 1, got {order}")
    return tuple((i, j) for i in range(order + 1) for j in range(order + 1) if (i, j) != (0, 0))


def normalised_pixels(intrinsics: Intrinsics, points: np.ndarray) -> np.ndarray:
    """Depth pixels (N, 2) of camera-frame points (N, 3), metres, normalised to [0, 1] over the image."""
    pixels = project(intrinsics, points)
    return pixels / np.array([intrinsics.width - 1, intrinsics.height - 1], dtype=np.float64)


def field_basis(uv: np.ndarray, order: int = DEFAULT_FIELD_ORDER) -> np.ndarray:
    """The field's basis (N, K) at normalised pixels (N, 2): ``cos(i pi u) cos(j pi v)`` per term."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CalibrationError(f"field_basis: pixels must have shape (N, 2), got {uv.shape}")
    cos_u = np.cos(np.pi * np.arange(order + 1)[None, :] * uv[:, :1])
    cos_v = np.cos(np.pi * np.arange(order + 1)[None, :] * uv[:, 1:])
    # Every (i, j) row-major, then without the constant term (0, 0): the order of field_terms.
    return (cos_u[:, :, None] * cos_v[:, None, :]).reshape(len(uv), -1)[:, 1:]


def field_rms(coeffs: np.ndarray, order: int = DEFAULT_FIELD_ORDER) -> float:
    """RMS over the image of the field with ``coeffs`` (K,) (relative, e.g. 0.001 = 0.1 % of depth)."""
    weights = np.array(
        [
            (_MEAN_SQUARE_ZERO if i == 0 else _MEAN_SQUARE_HIGHER)
            * (_MEAN_SQUARE_ZERO if j == 0 else _MEAN_SQUARE_HIGHER)
            for i, j in field_terms(order)
        ]
    )
    return float(np.sqrt(np.sum(weights * np.asarray(coeffs, dtype=np.float64) ** 2)))


@dataclass(frozen=True, slots=True)
class DepthCorrection:
    """One camera's depth correction: ``true = measured * scale * (1 + field(u, v))``.

    ``scale`` (dimensionless) multiplies depth on top of any factor booth.toml set (which feature
    extraction already applied); ``coeffs`` (K,) the field's coefficients for ``field_terms(order)``
    (empty when only the scale was estimated); ``width``, ``height`` the depth image size the pixel
    normalisation refers to (0 when there is no field).
    """

    scale: float
    coeffs: tuple[float, ...] = ()
    order: int = DEFAULT_FIELD_ORDER
    width: int = 0
    height: int = 0

    @property
    def has_field(self) -> bool:
        """True when a field (not only a scale) was estimated."""
        return len(self.coeffs) > 0

    @property
    def field_rms(self) -> float:
        """The field's RMS over the image, relative (0 without a field)."""
        return field_rms(np.array(self.coeffs), self.order) if self.has_field else 0.0

    def factors(self, uv: np.ndarray) -> np.ndarray:
        """Correction factors (N,) ``scale * (1 + field)`` at normalised pixels (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        if not self.has_field:
            return np.full(len(uv), self.scale)
        return self.scale * (1.0 + field_basis(uv, self.order) @ np.array(self.coeffs))

    def apply(self, points: np.ndarray, intrinsics: Intrinsics | None) -> np.ndarray:
        """Corrected camera-frame points (N, 3), metres; without intrinsics only the scale applies."""
        points = np.asarray(points, dtype=np.float64)
        if not self.has_field or intrinsics is None:
            return points * self.scale
        return points * self.factors(normalised_pixels(intrinsics, points))[:, None]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form (the extrinsics document's ``depth_correction``)."""
        return {
            "model": FIELD_MODEL if self.has_field else "scale",
            "formula": FORMULA,
            "pixel_normalisation": "u = column / (width - 1), v = row / (height - 1), depth pixels",
            "scale": self.scale,
            "order": self.order if self.has_field else 0,
            "terms": [list(term) for term in field_terms(self.order)] if self.has_field else [],
            "coeffs": list(self.coeffs),
            "width": self.width,
            "height": self.height,
            "field_rms": self.field_rms,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DepthCorrection:
        """Inverse of :meth:`to_dict`."""
        coeffs = tuple(float(c) for c in data.get("coeffs", ()))
        order = int(data.get("order") or DEFAULT_FIELD_ORDER)
        if coeffs and len(coeffs) != len(field_terms(order)):
            raise CalibrationError(f"depth correction: {len(coeffs)} coefficients for order {order}")
        return cls(float(data["scale"]), coeffs, order, int(data.get("width", 0)), int(data.get("height", 0)))


def _skew(vectors: np.ndarray) -> np.ndarray:
    """Cross-product matrices (N, 3, 3) of vectors (N, 3)."""
    x, y, z = vectors.T
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)


def exp_so3(rotvecs: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3), radians (Rodrigues)."""
    angles = np.linalg.norm(rotvecs, axis=1)
    small = angles < SMALL_ROTATION_RAD
    safe = np.where(small, 1.0, angles)
    k = _skew(rotvecs / safe[:, None])
    sin, cos = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    rotations = np.eye(3) + sin * k + (1 - cos) * (k @ k)
    rotations[small] = np.eye(3) + _skew(rotvecs[small])
    return rotations


def _face_moments(points: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """Count, centroid (3,) metres and scatter (3, 3) ``sum (p - centroid)(p - centroid)^T``, m^2,
    of a face's points (N, 3)."""
    centroid = points.sum(axis=0) / max(len(points), 1)
    spread = points - centroid
    return len(points), centroid, spread.T @ spread


def refit_cube_pose(camera_from_cube: np.ndarray, face_points: Sequence[np.ndarray], edge_m: float) -> np.ndarray:
    """Refit one cube pose (4, 4) to its face points (Gauss-Newton, point-to-plane, linear loss).

    ``face_points`` are the points (N_k, 3), metres, camera frame, of the pose's +x, +y, +z faces
    (its labelling); the edge is known. Starts from ``camera_from_cube``, which must be close.
    """
    return _refit(camera_from_cube, [_face_moments(points) for points in face_points], edge_m)


def _refit(
    camera_from_cube: np.ndarray, moments: Sequence[tuple[int, np.ndarray, np.ndarray]], edge_m: float
) -> np.ndarray:
    """:func:`refit_cube_pose` from the faces' :func:`_face_moments`."""
    rotation = camera_from_cube[:3, :3].copy()
    centre = camera_from_cube[:3, 3].copy()
    counts = np.array([count for count, _, _ in moments], dtype=np.float64)
    centroids = np.array([centroid for _, centroid, _ in moments])
    scatters = np.array([scatter for _, _, scatter in moments])
    affine = np.zeros((len(moments), POSE_ENTRIES + 1, 3))
    for _ in range(REFIT_ITERATIONS):
        normals = rotation.T[: len(moments)]  # face k's outward normal is column k (one to three faces)
        offsets = centroids - centre
        # A point's row [d r / d w, d r / d c, r] is affine in its offset e from its face's centroid,
        # A e + mean, so a face's rows add up to A scatter A^T + count mean mean^T: no pass over points.
        # Left perturbation R <- exp(w) R turns each normal by w x n; moving the centre shifts each plane by -n.
        affine[:, :3] = _skew(normals)
        affine[:, POSE_ENTRIES] = normals
        means = np.column_stack(
            [np.cross(normals, offsets), -normals, np.einsum("ki,ki->k", normals, offsets) - edge_m / 2]
        )
        gram = (affine @ scatters @ affine.transpose(0, 2, 1)).sum(axis=0) + means.T @ (counts[:, None] * means)
        # lstsq, not solve: with one or two faces the planes leave directions free (a singular gram),
        # and the minimum-norm step keeps the pose there as it was.
        step = -np.linalg.lstsq(gram[:POSE_ENTRIES, :POSE_ENTRIES], gram[:POSE_ENTRIES, POSE_ENTRIES], rcond=None)[0]
        rotation = exp_so3(step[None, :3])[0] @ rotation
        centre = centre + step[3:]
    return make_transform(rotation, centre)


def correct_observations(
    observations: Sequence[CubeObservation],
    corrections: Mapping[str, DepthCorrection],
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> list[CubeObservation]:
    """The observations with each camera's depth correction applied and the cube pose refitted.

    Face points (and centroids, normals) are corrected; ``camera_from_cube`` keeps its labelling and
    is refitted to the corrected points with the known edge. Cameras without a correction pass
    through unchanged.
    """
    intrinsics = intrinsics or {}
    result = []
    for observation in observations:
        correction = corrections.get(observation.serial)
        if correction is None:
            result.append(observation)
            continue
        points = tuple(correction.apply(f.points, intrinsics.get(observation.serial)) for f in observation.faces)
        moments = [_face_moments(face_points) for face_points in points]
        pose = _refit(observation.camera_from_cube, moments, observation.edge_m)
        result.append(_with_faces(observation, points, moments, pose))
    return result


def _with_faces(
    observation: CubeObservation,
    points: tuple[np.ndarray, ...],
    moments: Sequence[tuple[int, np.ndarray, np.ndarray]],
    camera_from_cube: np.ndarray,
) -> CubeObservation:
    planes = []
    for face, face_points, (count, centroid, scatter) in zip(observation.faces, points, moments, strict=True):
        # The plane's normal is the scatter's least direction; its variance there is the points' mean square offset.
        variances, directions = np.linalg.eigh(scatter)
        normal = directions[:, 0] if directions[:, 0] @ face.normal > 0 else -directions[:, 0]
        rms = float(np.sqrt(max(variances[0], 0.0) / count))
        planes.append(FacePlane(normal=normal, centroid=centroid, points=face_points, rms_m=rms))
    return replace(observation, camera_from_cube=camera_from_cube, faces=tuple(planes))

"""Rigid alignment of plane features (centroids and normals) and the paper's alignment error.

The paper (section 3.5) aligns each camera's cube planes to a reference view with a Procrustes
analysis "conducted jointly on the centroids and normals", and scores an alignment with
``Error = alpha * Distance Error + beta * Angular Error``. Both live here, with no notion of cameras.
"""

from __future__ import annotations

import numpy as np

from calibration.errors import CalibrationError
from calibration.transforms import apply_transform, make_transform

# A unit normal counts like a point this far from the centroids: about the lever arm of the 250 mm
# cube's face centres (125 mm), so positions and directions pull on the rotation comparably.
DEFAULT_NORMAL_WEIGHT_M = 0.1
DEFAULT_ALPHA = 1.0  # weight of the mean centroid distance in metres (dimensionless)
# Metres of error per radian of mean normal angle: 1 deg counts like 1.7 mm, roughly how far a 1 deg
# tilt moves a face centre of the 250 mm cube seen from a metre away.
DEFAULT_BETA_M_PER_RAD = 0.1


def _check_vectors(array: object, name: str) -> np.ndarray:
    """Return ``array`` as finite float64 (N, 3), or raise naming ``name``."""
    vectors = np.asarray(array, dtype=np.float64)
    if vectors.ndim != 2 or vectors.shape[1] != 3:
        raise CalibrationError(f"{name}: expected shape (N, 3), got {vectors.shape}")
    if not np.all(np.isfinite(vectors)):
        raise CalibrationError(f"{name}: contains non-finite values")
    return vectors


def _check_features(
    src_centroids: object, src_normals: object, dst_centroids: object, dst_normals: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    arrays = (
        _check_vectors(src_centroids, "src_centroids"),
        _check_vectors(src_normals, "src_normals"),
        _check_vectors(dst_centroids, "dst_centroids"),
        _check_vectors(dst_normals, "dst_normals"),
    )
    if len({len(array) for array in arrays}) != 1:
        raise CalibrationError(f"feature counts differ: {[len(array) for array in arrays]}")
    if len(arrays[0]) == 0:
        raise CalibrationError("no features to align")
    return arrays


def _check_weights(weights: object | None, count: int) -> np.ndarray:
    if weights is None:
        return np.full(count, 1.0 / count)
    array = np.asarray(weights, dtype=np.float64)
    if array.shape != (count,) or not np.all(np.isfinite(array)) or np.any(array < 0) or array.sum() <= 0:
        raise CalibrationError(f"weights: expected {count} finite non-negative values with a positive sum")
    return array / array.sum()


def align_planes(
    src_centroids: np.ndarray,
    src_normals: np.ndarray,
    dst_centroids: np.ndarray,
    dst_normals: np.ndarray,
    normal_weight_m: float = DEFAULT_NORMAL_WEIGHT_M,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Rigid ``dst_from_src`` (4, 4) that best maps source planes onto destination planes.

    Minimises ``sum_i w_i (|R c_i + t - d_i|^2 + normal_weight_m^2 |R n_i - m_i|^2)`` in closed
    form (weighted Kabsch without scale): normals constrain only the rotation, as if each were a
    point ``normal_weight_m`` metres along it; the translation comes from the centroids alone.

    ``src_centroids``, ``dst_centroids`` (N, 3) metres; ``src_normals``, ``dst_normals`` (N, 3)
    unit vectors, row i of each describing the same plane; ``weights`` (N,) optional, relative.
    The result is a proper rotation (no reflection) even for degenerate input.
    """
    src_c, src_n, dst_c, dst_n = _check_features(src_centroids, src_normals, dst_centroids, dst_normals)
    if not np.isfinite(normal_weight_m) or normal_weight_m < 0:
        raise CalibrationError(f"normal_weight_m must be finite and >= 0, got {normal_weight_m}")
    w = _check_weights(weights, len(src_c))
    src_mean = w @ src_c
    dst_mean = w @ dst_c
    covariance = ((src_c - src_mean) * w[:, None]).T @ (dst_c - dst_mean)
    covariance += normal_weight_m**2 * (src_n * w[:, None]).T @ dst_n
    u, _, vt = np.linalg.svd(covariance)
    # Flip the least significant axis when the best orthogonal fit is a reflection.
    correction = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T)) or 1.0])
    rotation = vt.T @ correction @ u.T
    return make_transform(rotation, dst_mean - rotation @ src_mean)


def plane_residuals(
    src_centroids: np.ndarray,
    src_normals: np.ndarray,
    dst_centroids: np.ndarray,
    dst_normals: np.ndarray,
    dst_from_src: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-plane centroid distance (N,) in metres and normal angle (N,) in radians after ``dst_from_src``.

    Inputs as in :func:`align_planes`; ``dst_from_src`` (4, 4) defaults to the identity (features
    already in one frame).
    """
    src_c, src_n, dst_c, dst_n = _check_features(src_centroids, src_normals, dst_centroids, dst_normals)
    if dst_from_src is not None:
        src_c = apply_transform(dst_from_src, src_c)
        src_n = src_n @ dst_from_src[:3, :3].T
    distances = np.linalg.norm(src_c - dst_c, axis=1)
    return distances, vector_angles(src_n, dst_n)


def vector_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in radians between matching rows of two (..., 3) arrays of vectors (any length)."""
    # atan2 of cross and dot stays accurate near 0 and pi, where arccos of the dot does not.
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.arctan2(cross, np.einsum("...i,...i->...", a, b))


def alignment_error(
    src_centroids: np.ndarray,
    src_normals: np.ndarray,
    dst_centroids: np.ndarray,
    dst_normals: np.ndarray,
    dst_from_src: np.ndarray | None = None,
    alpha: float = DEFAULT_ALPHA,
    beta: float = DEFAULT_BETA_M_PER_RAD,
) -> float:
    """The paper's ``alpha * mean centroid distance + beta * mean normal angle``.

    Distance in metres, angle in radians, so with the defaults (``alpha`` dimensionless,
    ``beta`` in metres per radian) the error is in metres. Inputs as in :func:`plane_residuals`.
    """
    distances, angles = plane_residuals(src_centroids, src_normals, dst_centroids, dst_normals, dst_from_src)
    return float(alpha * distances.mean() + beta * angles.mean())

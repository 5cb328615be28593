"""Rigid transforms as 4x4 homogeneous matrices, named ``a_from_b`` (``p_a = a_from_b @ p_b``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError

ORTHONORMAL_TOLERANCE = 1e-6  # max |R^T R - I| accepted as a rotation


def check_transform(matrix: object, name: str = "transform") -> np.ndarray:
    """Return ``matrix`` as a float64 (4, 4) rigid transform, or raise naming ``name``."""
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape != (4, 4):
        raise CalibrationError(f"{name}: expected shape (4, 4), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise CalibrationError(f"{name}: contains non-finite values")
    rotation = array[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > ORTHONORMAL_TOLERANCE or np.linalg.det(rotation) < 0:
        raise CalibrationError(f"{name}: upper-left 3x3 block is not a rotation")
    if np.abs(array[3] - [0, 0, 0, 1]).max() > ORTHONORMAL_TOLERANCE:
        raise CalibrationError(f"{name}: last row must be [0, 0, 0, 1]")
    return array


def make_transform(rotation: np.ndarray | Rotation, translation: np.ndarray) -> np.ndarray:
    """Build a 4x4 transform from a rotation (3x3 matrix or scipy Rotation) and a translation (3,) in metres."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation.as_matrix() if isinstance(rotation, Rotation) else np.asarray(rotation, dtype=np.float64)
    matrix[:3, 3] = np.asarray(translation, dtype=np.float64)
    return matrix


def invert_transform(a_from_b: np.ndarray) -> np.ndarray:
    """Return ``b_from_a`` for a rigid ``a_from_b``."""
    rotation = a_from_b[:3, :3]
    return make_transform(rotation.T, -rotation.T @ a_from_b[:3, 3])


def apply_transform(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points (N, 3) from frame b to frame a."""
    return np.asarray(points_b, dtype=np.float64) @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def rotation_angle_deg(a_from_b: np.ndarray, estimate_a_from_b: np.ndarray) -> float:
    """Angle in degrees of the rotation between two transforms' rotation parts."""
    delta = a_from_b[:3, :3].T @ estimate_a_from_b[:3, :3]
    return float(np.degrees(Rotation.from_matrix(delta).magnitude()))


def translation_distance_m(a_from_b: np.ndarray, estimate_a_from_b: np.ndarray) -> float:
    """Distance in metres between two transforms' translations."""
    return float(np.linalg.norm(a_from_b[:3, 3] - estimate_a_from_b[:3, 3]))


def random_transform(
    rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation_m: float = 1.0
) -> np.ndarray:
    """A seeded random rigid transform for tests: rotation up to ``max_angle_deg``, translation in a cube."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0, max_angle_deg))
    return make_transform(Rotation.from_rotvec(axis * angle), rng.uniform(-max_translation_m, max_translation_m, 3))

"""Joint centroid + normal Procrustes and the paper's alignment error."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.procrustes import align_planes, alignment_error, plane_residuals
from calibration.transforms import (
    apply_transform,
    make_transform,
    random_transform,
    rotation_angle_deg,
    translation_distance_m,
)

NOISE_M = 0.001  # 1 mm on every centroid
NORMAL_NOISE_RAD = 0.002  # about what a PCA normal of a few hundred 1 mm-noise points carries


def random_planes(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (count, 3) within a metre and unit normals (count, 3)."""
    normals = rng.normal(size=(count, 3))
    return rng.uniform(-1, 1, (count, 3)), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_recovers_a_known_transform_exactly_without_noise() -> None:
    rng = np.random.default_rng(1)
    dst_from_src = random_transform(rng)
    centroids, normals = random_planes(rng, 6)
    estimate = align_planes(
        centroids, normals, apply_transform(dst_from_src, centroids), normals @ dst_from_src[:3, :3].T
    )
    assert np.abs(estimate - dst_from_src).max() < 1e-9


def test_recovers_a_known_transform_with_noise() -> None:
    rng = np.random.default_rng(2)
    dst_from_src = random_transform(rng)
    centroids, normals = random_planes(rng, 60)
    dst_centroids = apply_transform(dst_from_src, centroids) + rng.normal(0, NOISE_M, centroids.shape)
    dst_normals = Rotation.from_rotvec(rng.normal(0, NORMAL_NOISE_RAD, (60, 3))).apply(normals @ dst_from_src[:3, :3].T)
    estimate = align_planes(centroids, normals, dst_centroids, dst_normals)
    assert rotation_angle_deg(dst_from_src, estimate) < 0.1
    assert translation_distance_m(dst_from_src, estimate) < 0.001


def test_normals_fix_the_rotation_when_centroids_cannot() -> None:
    # One centroid says nothing about rotation; three normals pin it.
    rng = np.random.default_rng(3)
    dst_from_src = random_transform(rng)
    centroid = np.zeros((3, 3))
    normals = np.eye(3)
    estimate = align_planes(
        centroid, normals, apply_transform(dst_from_src, centroid), normals @ dst_from_src[:3, :3].T
    )
    assert np.abs(estimate - dst_from_src).max() < 1e-9


def test_never_returns_a_reflection() -> None:
    rng = np.random.default_rng(4)
    centroids, normals = random_planes(rng, 5)
    mirrored = centroids * [1, 1, -1]
    estimate = align_planes(centroids, normals, mirrored, normals * [1, 1, -1])
    assert np.linalg.det(estimate[:3, :3]) == pytest.approx(1.0)


def test_zero_weight_ignores_a_feature() -> None:
    rng = np.random.default_rng(5)
    dst_from_src = random_transform(rng)
    centroids, normals = random_planes(rng, 8)
    dst_centroids = apply_transform(dst_from_src, centroids)
    dst_centroids[0] += 0.5  # a gross outlier
    weights = np.ones(8)
    weights[0] = 0.0
    estimate = align_planes(centroids, normals, dst_centroids, normals @ dst_from_src[:3, :3].T, weights=weights)
    assert np.abs(estimate - dst_from_src).max() < 1e-9


def test_alignment_error_is_alpha_distance_plus_beta_angle() -> None:
    centroids = np.zeros((2, 3))
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    angle_rad = np.radians(2.0)
    tilted = np.array([[0.0, np.sin(angle_rad), np.cos(angle_rad)]] * 2)
    shifted = centroids + np.array([0.003, 0.0, 0.004])  # 5 mm
    error = alignment_error(centroids, normals, shifted, tilted, alpha=2.0, beta=0.5)
    assert error == pytest.approx(2.0 * 0.005 + 0.5 * angle_rad)
    distances, angles = plane_residuals(centroids, normals, shifted, tilted)
    assert distances == pytest.approx([0.005, 0.005])
    assert angles == pytest.approx([angle_rad, angle_rad])


def test_alignment_error_applies_the_transform() -> None:
    rng = np.random.default_rng(6)
    dst_from_src = random_transform(rng)
    centroids, normals = random_planes(rng, 4)
    dst = apply_transform(dst_from_src, centroids), normals @ dst_from_src[:3, :3].T
    assert alignment_error(centroids, normals, *dst, dst_from_src=dst_from_src) == pytest.approx(0.0, abs=1e-12)
    assert alignment_error(centroids, normals, *dst) > 0.01


@pytest.mark.parametrize(
    ("src", "dst"),
    [
        (np.zeros((3, 2)), np.zeros((3, 2))),  # not (N, 3)
        (np.zeros((3, 3)), np.zeros((4, 3))),  # counts differ
        (np.full((3, 3), np.nan), np.zeros((3, 3))),
        (np.zeros((0, 3)), np.zeros((0, 3))),
    ],
)
def test_rejects_malformed_input(src: np.ndarray, dst: np.ndarray) -> None:
    with pytest.raises(CalibrationError):
        align_planes(src, np.ones_like(src), dst, np.ones_like(dst))


def test_rejects_negative_normal_weight() -> None:
    with pytest.raises(CalibrationError, match="normal_weight_m"):
        align_planes(np.zeros((3, 3)), np.eye(3), np.zeros((3, 3)), np.eye(3), normal_weight_m=-1.0)


def test_identity_for_identical_features() -> None:
    rng = np.random.default_rng(7)
    centroids, normals = random_planes(rng, 3)
    assert (
        np.abs(align_planes(centroids, normals, centroids, normals) - make_transform(np.eye(3), np.zeros(3))).max()
        < 1e-12
    )

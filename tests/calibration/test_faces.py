"""Face extraction on seeded synthetic cube clouds (``calibration.cube_fit.sample_visible_faces``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.cube_fit import sample_visible_faces
from calibration.errors import CalibrationError
from calibration.faces import UNASSIGNED, FaceExtractionParams, extract_faces, fit_plane
from calibration.observation import FACE_NORMALS_CUBE
from calibration.point_cloud import estimate_normals
from calibration.transforms import make_transform

CORNER_TO_CAMERA = Rotation.align_vectors([[0.0, 0.0, -1.0]], [[1.0, 1.0, 1.0]])[0]  # +x, +y, +z face the camera


def corner_pose(rng: np.random.Generator, distance_m: float = 1.2, max_tilt_deg: float = 12.0) -> np.ndarray:
    """A cube pose (4, 4) in the camera frame showing three faces."""
    axis = rng.normal(size=3)
    tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0.0, max_tilt_deg)))
    return make_transform(tilt * CORNER_TO_CAMERA, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), distance_m])


def cube_cloud(
    rng: np.random.Generator, camera_from_cube: np.ndarray, n_points: int = 10_000, noise_m: float = 0.001
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy visible-face points (N, 3) with normals (N, 3) estimated from neighbours, as the pipeline would."""
    points, _, _ = sample_visible_faces(rng, camera_from_cube, n_points, noise_m)
    return points, estimate_normals(points)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_fit_plane_recovers_known_plane() -> None:
    rng = np.random.default_rng(0)
    normal = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])  # facing the camera
    offset_m = 0.9  # n . x + d = 0 with d = 0.9 puts the plane 0.9 m in front of the camera
    basis = np.linalg.svd(normal[None])[2][1:]  # two in-plane directions
    points = (
        rng.uniform(-0.125, 0.125, (3000, 2)) @ basis - normal * offset_m + rng.normal(0, 0.001, (3000, 1)) * normal
    )
    plane = fit_plane(points)
    assert angle_deg(plane.normal, normal) < 0.1
    assert plane.offset_m == pytest.approx(offset_m, abs=0.0005)
    assert plane.rms_m == pytest.approx(0.001, rel=0.1)
    assert plane.normal @ plane.centroid < 0  # oriented towards the camera


def test_fit_plane_needs_three_points() -> None:
    with pytest.raises(CalibrationError, match="fit plane"):
        fit_plane(np.zeros((2, 3)))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_extracts_three_faces(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera_from_cube = corner_pose(rng)
    points, normals = cube_cloud(rng, camera_from_cube)
    faces = extract_faces(points, normals, rng=np.random.default_rng(seed))
    assert len(faces.planes) == 3 and faces.converged
    truth = FACE_NORMALS_CUBE[[0, 2, 4]] @ camera_from_cube[:3, :3].T  # the visible +x, +y, +z faces
    matched = sorted(int(np.argmax(truth @ plane.normal)) for plane in faces.planes)
    assert matched == [0, 1, 2]
    for plane in faces.planes:
        assert angle_deg(plane.normal, truth[np.argmax(truth @ plane.normal)]) < 0.2
        assert np.all(faces.labels[plane.indices] == faces.planes.index(plane))
    sizes = [len(plane.indices) for plane in faces.planes]
    assert sizes == sorted(sizes, reverse=True)
    # Edge points, whose normals blend two faces, belong to neither.
    assert 0 < np.count_nonzero(faces.labels == UNASSIGNED) < 0.2 * len(points)


def test_two_visible_faces_are_merged_into_two_planes() -> None:
    rng = np.random.default_rng(4)
    # Looking at a vertical edge: k-means must split one face in two, and merging joins it again.
    edge_on = make_transform(Rotation.from_euler("y", 40, degrees=True), [0.05, 0.0, 1.2])
    points, normals = cube_cloud(rng, edge_on)
    faces = extract_faces(points, normals, rng=rng)
    assert len(faces.planes) == 2
    assert 80 < angle_deg(faces.planes[0].normal, faces.planes[1].normal) < 100


def test_far_outliers_belong_to_no_face() -> None:
    rng = np.random.default_rng(5)
    points, normals = cube_cloud(rng, corner_pose(rng))
    behind = points[:500] * 1.3  # a patch of background 30 % further along the same rays
    cloud = np.vstack([points, behind])
    faces = extract_faces(cloud, np.vstack([normals, estimate_normals(behind)]), rng=rng)
    assert len(faces.planes) == 3
    assert np.all(faces.labels[len(points) :] == UNASSIGNED)


def test_same_seed_same_result() -> None:
    rng = np.random.default_rng(6)
    points, normals = cube_cloud(rng, corner_pose(rng))
    first = extract_faces(points, normals, rng=np.random.default_rng(42))
    second = extract_faces(points, normals, rng=np.random.default_rng(42))
    np.testing.assert_array_equal(first.labels, second.labels)


def test_too_few_points_give_no_faces() -> None:
    rng = np.random.default_rng(7)
    points, normals = cube_cloud(rng, corner_pose(rng), n_points=40)
    faces = extract_faces(points, normals, rng=rng)
    assert faces.planes == () and not faces.converged and np.all(faces.labels == UNASSIGNED)


def test_iterations_are_bounded() -> None:
    rng = np.random.default_rng(8)
    points, normals = cube_cloud(rng, corner_pose(rng))
    faces = extract_faces(points, normals, FaceExtractionParams(max_iterations=1), rng)
    assert faces.iterations == 1 and not faces.converged and len(faces.planes) == 3


def test_rejects_malformed_clouds() -> None:
    with pytest.raises(CalibrationError, match="must both be"):
        extract_faces(np.zeros((10, 3)), np.zeros((9, 3)))
    with pytest.raises(CalibrationError, match="non-finite"):
        extract_faces(np.full((10, 3), np.nan), np.zeros((10, 3)))
    with pytest.raises(CalibrationError, match="orthogonality_tolerance_deg"):
        FaceExtractionParams(orthogonality_tolerance_deg=95.0)

"""The orthogonal cube model on seeded synthetic clouds, with and without the tripod."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.cube_fit import (
    CubeFitParams,
    fit_cube,
    fit_cube_report,
    nearest_rotation,
    order_right_handed,
    sample_visible_faces,
)
from calibration.errors import CalibrationError
from calibration.faces import FaceExtraction, extract_faces, fit_plane
from calibration.observation import CUBE_EDGE_M, FACE_NORMALS_CUBE, CubeObservation, RejectedObservation
from calibration.point_cloud import estimate_normals
from calibration.transforms import apply_transform, invert_transform, make_transform

CORNER_TO_CAMERA = Rotation.align_vectors([[0.0, 0.0, -1.0]], [[1.0, 1.0, 1.0]])[0]  # +x, +y, +z face the camera
HALF = CUBE_EDGE_M / 2


def corner_pose(rng: np.random.Generator, distance_m: float = 1.2, max_tilt_deg: float = 12.0) -> np.ndarray:
    """A cube pose (4, 4) in the camera frame showing its +x, +y, +z faces."""
    axis = rng.normal(size=3)
    tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0.0, max_tilt_deg)))
    return make_transform(tilt * CORNER_TO_CAMERA, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), distance_m])


def cylinder(
    rng: np.random.Generator,
    start_cube: np.ndarray,
    end_cube: np.ndarray,
    radius_m: float,
    n_points: int,
    camera_from_cube: np.ndarray,
    noise_m: float = 0.001,
) -> np.ndarray:
    """Camera-facing surface points (M, 3) of a cylinder given in cube coordinates, in the camera frame."""
    axis = end_cube - start_cube
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 * np.linalg.norm(axis) else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis / np.linalg.norm(axis), u)
    angle, along = rng.uniform(0, 2 * np.pi, n_points), rng.uniform(0, 1, n_points)
    radial = np.outer(np.cos(angle), u) + np.outer(np.sin(angle), w)
    points = apply_transform(camera_from_cube, start_cube + np.outer(along, axis) + radius_m * radial)
    facing = np.einsum("ij,ij->i", radial @ camera_from_cube[:3, :3].T, -points) > 0
    points = points[facing]
    return points + rng.normal(0.0, noise_m, (len(points), 1)) * points / np.linalg.norm(points, axis=1, keepdims=True)


def observe(points: np.ndarray, rng: np.random.Generator, params: CubeFitParams | None = None):
    faces = extract_faces(points, estimate_normals(points), rng=rng)
    return fit_cube_report(faces, "cam", "h1", CUBE_EDGE_M, params)


def pose_errors(observation: CubeObservation, camera_from_cube: np.ndarray) -> tuple[float, float]:
    """Rotation error (deg) up to the cube's symmetries (face normals as sets) and centre error (m)."""
    truth = FACE_NORMALS_CUBE @ camera_from_cube[:3, :3].T
    fitted = observation.camera_from_cube[:3, :3].T
    angles = np.degrees(np.arccos(np.clip((fitted @ truth.T).max(axis=1), -1.0, 1.0)))
    return float(angles.max()), float(np.linalg.norm(observation.camera_from_cube[:3, 3] - camera_from_cube[:3, 3]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_known_cube_pose(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera_from_cube = corner_pose(rng)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.001)
    observation = observe(points, rng).result
    assert isinstance(observation, CubeObservation), observation
    angle_deg, centre_m = pose_errors(observation, camera_from_cube)
    assert angle_deg < 0.2
    assert centre_m < 0.001
    rotation = observation.camera_from_cube[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    for k, face in enumerate(observation.faces):
        np.testing.assert_allclose(face.normal, rotation[:, k])  # the model's normals, exactly orthogonal
        assert face.normal @ face.centroid < 0  # out of the cube = towards the camera
    assert observation.rms_m == pytest.approx(0.00058, rel=0.25)  # 1 mm along rays at ~55 deg to the faces
    assert 0.8 < observation.quality <= 1.0
    assert observation.edge_m == CUBE_EDGE_M


def test_points_lie_on_model_faces() -> None:
    rng = np.random.default_rng(3)
    camera_from_cube = corner_pose(rng)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 6000, noise_m=0.001)
    observation = observe(points, rng).result
    assert isinstance(observation, CubeObservation)
    local = apply_transform(invert_transform(observation.camera_from_cube), observation.points)
    assert np.all(np.abs(local) <= HALF + 0.01)
    for k, face in enumerate(observation.faces):
        on_face = apply_transform(invert_transform(observation.camera_from_cube), face.points)[:, k]
        assert np.abs(on_face - HALF).max() < 0.008


def test_tripod_points_do_not_bias_the_cube() -> None:
    rng = np.random.default_rng(4)
    camera_from_cube = corner_pose(rng, max_tilt_deg=5.0)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.001)
    down = np.array([0.0, 0.0, -1.0])
    column = cylinder(rng, HALF * down, 0.6 * down, 0.016, 3000, camera_from_cube)  # under the hidden -z face
    # A rod touching the +x face along its length and running on below the cube: close to that
    # face's plane, with normals like it, so only the cube's extent can tell it apart.
    rod_axis_x = HALF + 0.006
    rod = cylinder(
        rng, np.array([rod_axis_x, 0.0, 0.0]), np.array([rod_axis_x, 0.0, -0.5]), 0.006, 3000, camera_from_cube
    )
    threaded = cylinder(
        rng, np.array([0.0, 0.0, HALF]), np.array([0.0, 0.0, HALF + 0.08]), 0.006, 300, camera_from_cube
    )
    report = observe(np.vstack([points, column, rod, threaded]), rng)
    assert isinstance(report.result, CubeObservation), report.result
    angle_deg, centre_m = pose_errors(report.result, camera_from_cube)
    assert centre_m < 0.001
    assert angle_deg < 0.2
    assert report.outliers_removed > 0


def side_pose(rng: np.random.Generator) -> np.ndarray:
    """A cube pose (4, 4) level with the camera, turned to show two side faces (its z axis vertical)."""
    turn = Rotation.from_euler("y", rng.uniform(30, 60), degrees=True) * Rotation.from_euler(
        "x", rng.uniform(-3, 3), degrees=True
    )
    return make_transform(turn, [rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(1.0, 1.4)])


def partial_errors(observation: CubeObservation, camera_from_cube: np.ndarray) -> tuple[float, float, float]:
    """Worst angle (deg) of the seen faces' normals to the true ones, and the centre error (m)
    along the observation's +z (two faces: their shared edge) and across it."""
    truth = FACE_NORMALS_CUBE @ camera_from_cube[:3, :3].T
    seen = observation.camera_from_cube[:3, :3].T[: len(observation.faces)]
    angle = float(np.degrees(np.arccos(np.clip((seen @ truth.T).max(axis=1), -1.0, 1.0))).max())
    offset = observation.camera_from_cube[:3, 3] - camera_from_cube[:3, 3]
    along = float(offset @ observation.camera_from_cube[:3, 2])
    return angle, abs(along), float(np.linalg.norm(offset - along * observation.camera_from_cube[:3, 2]))


@pytest.mark.parametrize("seed", range(6))
def test_two_faces_fix_the_rotation_and_the_outline_the_centre_along_their_edge(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera_from_cube = side_pose(rng)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.001)
    observation = observe(points, rng).result
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 2 and not observation.complete and observation.pose_known
    angle_deg, along_m, across_m = partial_errors(observation, camera_from_cube)
    # Measured over these seeds: 0.018 deg, 0.27 mm along the edge (outline), 0.02 mm across (planes).
    assert angle_deg < 0.03
    assert across_m < 0.0005
    assert along_m < 0.0004
    assert along_m < observation.edge_centre_sigma_m < 0.002  # 1.2 mm: a third of the 3.5 mm point spacing
    rotation = observation.camera_from_cube[:3, :3]
    for k, face in enumerate(observation.faces):
        np.testing.assert_allclose(face.normal, rotation[:, k])
    assert rotation[:, 2] @ [0.0, -1.0, 0.0] > 0.99  # their shared edge, +z, points up the image
    assert 0.5 < observation.quality < 0.7  # two of three faces


def test_a_cut_outline_leaves_the_centre_along_the_edge_unmeasured() -> None:
    rng = np.random.default_rng(20)
    camera_from_cube = side_pose(rng)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.001)
    height = apply_transform(invert_transform(camera_from_cube), points) @ (camera_from_cube[:3, :3].T @ [0, -1, 0])
    hidden = height > HALF - 0.06  # something in front hides the top 60 mm of both faces
    observation = observe(points[~hidden], rng).result
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 2
    assert observation.edge_centre_sigma_m == np.inf and not observation.pose_known
    assert partial_errors(observation, camera_from_cube)[0] < 0.05  # the planes are as good as ever


@pytest.mark.parametrize("seed", range(3))
def test_one_face_fixes_its_plane(seed: int) -> None:
    rng = np.random.default_rng(30 + seed)
    turn = Rotation.from_euler("yz", [rng.uniform(-8, 8), rng.uniform(0, 90)], degrees=True)
    camera_from_cube = make_transform(turn * Rotation.from_euler("y", 90, degrees=True), [0.05, 0.0, 1.1])
    points, _, faces = sample_visible_faces(rng, camera_from_cube, 6000, noise_m=0.001)
    front = faces == np.bincount(faces).argmax()  # an occluder hides any sliver of a second face
    points, faces = points[front], faces[front]
    observation = observe(points, rng).result
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 1 and not observation.pose_known
    assert observation.edge_centre_sigma_m == np.inf
    face = observation.faces[0]
    true_normal = FACE_NORMALS_CUBE[faces[0]] @ camera_from_cube[:3, :3].T
    assert np.degrees(np.arccos(min(1.0, face.normal @ true_normal))) < 0.1
    assert abs(true_normal @ (face.centroid - camera_from_cube[:3, 3]) - HALF) < 0.0005
    # The rest of the pose is the outline's placeholder: the square's middle, turned like its sides.
    assert pose_errors(observation, camera_from_cube)[0] < 2.0


def test_the_papers_rule_rejects_partial_views() -> None:
    rng = np.random.default_rng(5)
    points, _, _ = sample_visible_faces(rng, side_pose(rng), 10_000, noise_m=0.001)
    result = observe(points, rng, CubeFitParams(min_visible_faces=3)).result
    assert isinstance(result, RejectedObservation)
    assert result.reason == "only 2 faces visible (need 3)"
    assert (result.serial, result.position) == ("cam", "h1")


def test_too_few_points_is_rejected() -> None:
    rng = np.random.default_rng(6)
    points, _, _ = sample_visible_faces(rng, corner_pose(rng), 1000, noise_m=0.001)
    result = observe(points, rng).result
    assert isinstance(result, RejectedObservation)
    assert re.fullmatch(r"too few cube points \(\d+ < 1500\)", result.reason), result.reason


def test_non_orthogonal_planes_are_rejected() -> None:
    rng = np.random.default_rng(7)
    # Three planes through points 1 m away whose normals make 71.3 deg with each other.
    cos = np.cos(np.radians(71.3))
    gram = np.full((3, 3), cos) + (1 - cos) * np.eye(3)
    normals = np.linalg.cholesky(gram) @ CORNER_TO_CAMERA.as_matrix().T  # rows: unit normals facing the camera
    planes = []
    for k, normal in enumerate(normals):
        basis = np.linalg.svd(normal[None])[2][1:]
        points = rng.uniform(-0.1, 0.1, (800, 2)) @ basis - normal * 1.0
        planes.append(fit_plane(points, np.arange(800) + 800 * k))
    result = fit_cube(FaceExtraction(tuple(planes), np.zeros(2400, dtype=int), 1, True), "cam", "h1")
    assert isinstance(result, RejectedObservation)
    assert result.reason == "faces not orthogonal (angle 71.3 deg)"


def test_large_residual_is_rejected() -> None:
    rng = np.random.default_rng(8)
    points, _, _ = sample_visible_faces(rng, corner_pose(rng), 10_000, noise_m=0.001)
    result = observe(points, rng, CubeFitParams(max_rms_m=0.0003)).result
    assert isinstance(result, RejectedObservation)
    assert re.fullmatch(r"fit residual too large \(0\.\d mm\)", result.reason), result.reason


def test_quality_falls_with_noise() -> None:
    qualities = []
    for noise_m in (0.0005, 0.003):
        rng = np.random.default_rng(9)
        points, _, _ = sample_visible_faces(rng, corner_pose(rng), 10_000, noise_m=noise_m)
        observation = observe(points, rng).result
        assert isinstance(observation, CubeObservation)
        qualities.append(observation.quality)
    assert 0 <= qualities[1] < qualities[0] <= 1


def test_fits_other_edge_lengths() -> None:
    rng = np.random.default_rng(10)
    camera_from_cube = corner_pose(rng, distance_m=0.9)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.0005, edge_m=0.2)
    faces = extract_faces(points, estimate_normals(points), rng=rng)
    observation = fit_cube(faces, "cam", "h1", edge_m=0.2)
    assert isinstance(observation, CubeObservation)
    assert pose_errors(observation, camera_from_cube)[1] < 0.001
    assert observation.edge_m == 0.2


def test_right_handed_order_puts_vertical_face_last() -> None:
    rng = np.random.default_rng(11)
    camera_from_cube = corner_pose(rng)
    points, _, _ = sample_visible_faces(rng, camera_from_cube, 10_000, noise_m=0.001)
    faces = extract_faces(points, estimate_normals(points), rng=rng)
    x, y, z = order_right_handed(faces.planes)
    assert np.cross(x.normal, y.normal) @ z.normal > 0.99
    assert abs(z.normal[1]) == max(abs(plane.normal[1]) for plane in faces.planes)


def test_nearest_rotation_projects_onto_so3() -> None:
    rng = np.random.default_rng(12)
    rotation = Rotation.random(random_state=12).as_matrix()
    noisy = rotation + rng.normal(0, 0.01, (3, 3))
    nearest = nearest_rotation(noisy)
    np.testing.assert_allclose(nearest.T @ nearest, np.eye(3), atol=1e-12)
    assert np.linalg.det(nearest) == pytest.approx(1.0)
    assert np.abs(nearest - rotation).max() < 0.03


def test_sampler_refuses_a_cube_it_cannot_see() -> None:
    behind = make_transform(np.eye(3), [0.0, 0.0, -1.0])
    with pytest.raises(CalibrationError, match="sees no face"):
        sample_visible_faces(np.random.default_rng(13), behind, 100)

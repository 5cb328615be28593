"""Scene planes: finding the floor and walls in a depth image, grouping them across cameras, and the
shared planes in the global solve (Jacobian, and the depth field they pin down across the image)."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from calibration.camera_model import deproject
from calibration.depth_model import DepthCorrection, field_basis
from calibration.errors import CalibrationError
from calibration.graph_calibration import calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.refinement import (
    CameraState,
    GlobalRefinement,
    RefinementParams,
    build_problem,
    refine_global_details,
)
from calibration.scene_planes import (
    ScenePlane,
    ScenePlaneParams,
    associate_planes,
    find_scene_planes,
    fit_plane,
    group_planes,
    pixel_uv,
    plane_in_frame,
)
from calibration.transforms import invert_transform, make_transform
from tests.calibration.synthetic import SyntheticBooth, room_depth, room_planes_world
from tests.calibration.test_depth_model import INTRINSICS, distorted_booth, recovered
from tests.calibration.test_refinement import assert_jacobian_matches_finite_differences

MAX_NORMAL_ERROR_DEG = 0.5  # 2000 points with 3-6 mm noise over metres: the fit is within a few hundredths
MAX_OFFSET_ERROR_M = 0.004
FIELD_IMPROVEMENT = 0.8  # with the walls and floor, the field's error over the whole image drops at least this much
CUBE_WINDOW = (slice(180, 300), slice(350, 500))  # where the cube would be: excluded from the planes
FAST_POINTS_PER_FACE = 100
DENSE_STRIDE, DENSE_SAMPLE = 2, 20_000  # plane points for the solve: ~1/20 of the image's pixels
GRID = np.column_stack([g.ravel() for g in np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 25))])


def _true_planes_camera(world_from_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The enclosure's planes (6, 3), (6,) in a camera's frame, normals towards the camera."""
    normals, offsets = room_planes_world()
    moved = [plane_in_frame(n, d, invert_transform(world_from_camera)) for n, d in zip(normals, offsets, strict=True)]
    return np.array([n for n, _ in moved]), np.array([d for _, d in moved])


@cache
def planar_booth() -> tuple[SyntheticBooth, dict[str, tuple[ScenePlane, ...]]]:
    """The distorted synthetic booth (scale bias and smooth field per camera) whose observations also
    carry the enclosure's planes as each camera would record them through the same depth errors.

    One render per camera, densely sampled, goes with its first observation: as many independent
    plane points as the solve takes per camera and plane (the same points in every observation
    would count their noise many times over).
    """
    booth, biases, fields = distorted_booth()
    rng = np.random.default_rng(7)
    exclude = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    exclude[CUBE_WINDOW] = True
    params = ScenePlaneParams(sample_points=DENSE_SAMPLE, max_points_per_plane=RefinementParams().max_points_per_plane)
    planes = {}
    for serial, pose in booth.world_from_camera.items():

        def factor(pixels: np.ndarray, serial: str = serial) -> np.ndarray:
            return biases[serial] * (1 + field_basis(pixel_uv(pixels, INTRINSICS)) @ fields[serial])

        depth = room_depth(pose, INTRINSICS, rng, factor, stride=DENSE_STRIDE)
        planes[serial] = find_scene_planes(depth, INTRINSICS, exclude, params, rng)
    first = {}
    for observation in booth.observations:
        first.setdefault(observation.serial, observation)
    observations = tuple(
        replace(o, scene_planes=planes[o.serial]) if first[o.serial] is o else o for o in booth.observations
    )
    return replace(booth, observations=observations), planes


def test_floor_and_walls_are_found_outside_the_cube() -> None:
    booth, _, _ = distorted_booth()
    serial = booth.rows[0][0]
    pose = booth.world_from_camera[serial]
    exclude = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    exclude[CUBE_WINDOW] = True
    params = ScenePlaneParams()
    planes = find_scene_planes(room_depth(pose, INTRINSICS, np.random.default_rng(1)), INTRINSICS, exclude, params,
                               np.random.default_rng(2))
    normals, offsets = _true_planes_camera(pose)

    assert len(planes) == 3  # a top corner camera sees the floor and the two far walls
    assert [p.inliers for p in planes] == sorted((p.inliers for p in planes), reverse=True)
    for plane in planes:
        match = int(np.argmax(normals @ plane.normal))
        assert np.degrees(np.arccos(min(1.0, normals[match] @ plane.normal))) < MAX_NORMAL_ERROR_DEG
        assert abs(plane.offset_m - offsets[match]) < MAX_OFFSET_ERROR_M
        assert plane.offset_m < 0  # the normal points to the camera's side
        assert len(plane.points) == params.max_points_per_plane < plane.inliers
        # Points are the deprojected pixels, none of them where the cube (and its margin) is.
        np.testing.assert_allclose(deproject(INTRINSICS, plane.pixels, plane.points[:, 2]), plane.points, atol=1e-9)
        rows, cols = plane.pixels[:, 1].astype(int), plane.pixels[:, 0].astype(int)
        margin = params.cube_margin_px
        inside = (
            (rows >= CUBE_WINDOW[0].start - margin) & (rows < CUBE_WINDOW[0].stop + margin)
            & (cols >= CUBE_WINDOW[1].start - margin) & (cols < CUBE_WINDOW[1].stop + margin)
        )
        assert not inside.any()
        assert 0.001 < plane.rms_m < 0.01  # the noise at 1.6-2.4 m
    assert find_scene_planes(np.zeros_like(exclude, dtype=float), INTRINSICS, exclude, params,
                             np.random.default_rng(0)) == ()
    assert find_scene_planes(np.ones_like(exclude, dtype=float), INTRINSICS, exclude,
                             replace(params, max_planes=0), np.random.default_rng(0)) == ()


def test_plane_transforms_and_fits_agree() -> None:
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-1, 1, (200, 2)), np.full(200, -2.0)])
    normal, offset, rms = fit_plane(points, np.zeros(3))
    np.testing.assert_allclose(normal, [0, 0, 1], atol=1e-12)
    assert offset == pytest.approx(-2.0) and rms == pytest.approx(0.0, abs=1e-12)
    a_from_b = make_transform(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float), [0.3, -0.2, 0.5])
    plane = ScenePlane(normal, offset, points, np.zeros((200, 2)), rms, 200)
    moved = plane.transformed(a_from_b)
    np.testing.assert_allclose(moved.points @ moved.normal, moved.offset_m, atol=1e-12)
    back = moved.transformed(invert_transform(a_from_b))
    np.testing.assert_allclose(back.normal, normal, atol=1e-12)
    assert back.offset_m == pytest.approx(offset)
    with pytest.raises(CalibrationError):
        fit_plane(points[:2], np.zeros(3))


def test_planes_are_grouped_across_cameras_in_the_reference_frame() -> None:
    booth, planes = planar_booth()
    groups = group_planes(planes, booth.truth, {})
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    normals, offsets = room_planes_world()
    true = [plane_in_frame(n, d, reference_from_world) for n, d in zip(normals, offsets, strict=True)]
    seen = set()
    for group in groups:
        assert len(group) >= 2
        for serial, own in group.items():
            assert len(own) == 1  # one camera's plane never lands in two groups, nor two of its planes in one
            normal, offset = plane_in_frame(own[0].normal, own[0].offset_m, booth.truth[serial])
            match = int(np.argmax([n @ normal for n, _ in true]))
            assert abs(offset - true[match][1]) < 0.05  # through the injected scale and field
            seen.add(match)
        labels = {int(np.argmax([n @ plane_in_frame(p.normal, p.offset_m, booth.truth[s])[0] for n, _ in true]))
                  for s, own in group.items() for p in own}
        assert len(labels) == 1
    # Floor (top row only) and the four walls (three cameras on each of two pillars each).
    assert seen == {0, 2, 3, 4, 5} and len(groups) == 5
    assert sorted(len(g) for g in groups) == [4, 6, 6, 6, 6]


def test_association_is_greedy_heaviest_first() -> None:
    normals = np.array([[0, 0, 1], [0, 0, 1], [0, 0.05, 1], [1, 0, 0], [0, 0, -1]], dtype=float)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.array([0.0, 0.02, -0.03, -1.0, -2.4])
    labels = associate_planes(normals, offsets, np.array([5, 1, 1, 9, 2]), 10.0, 0.15)
    assert labels.tolist() == [1, 1, 1, 0, 2]
    apart = associate_planes(normals[:2], np.array([0.0, 0.5]), np.ones(2), 10.0, 0.15)
    assert apart.tolist() == [0, 1]  # parallel but half a metre apart: two planes
    with pytest.raises(CalibrationError):
        associate_planes(normals, offsets[:2], np.ones(5), 10.0, 0.15)


def test_params_are_validated() -> None:
    for bad in ({"max_planes": -1}, {"sample_points": 2}, {"distance_threshold_m": 0.0}, {"min_inlier_fraction": 0.0}):
        with pytest.raises(CalibrationError):
            ScenePlaneParams(**bad)
    with pytest.raises(CalibrationError):
        RefinementParams(max_points_per_plane=2)


def test_analytic_jacobian_with_planes_matches_finite_differences() -> None:
    booth, _ = planar_booth()
    initial = calibrate_paper(booth.observations, booth.rows)
    params = RefinementParams(max_points_per_face=4, max_points_per_plane=5, min_field_observations=1)
    cameras = {c.serial: CameraState(c.T_reference_from_camera, DepthCorrection(1.0)) for c in initial.cameras}
    cubes = {pose.position: pose.T_reference_from_cube for pose in initial.cube_poses}
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    intrinsics = {serial: INTRINSICS for row in booth.rows for serial in row}
    problem = build_problem(booth.observations[:40], cameras, cubes, symmetries, booth.reference, params, intrinsics)
    assert len(problem.plane_offsets) >= 3 and len(problem.plane_points) > 0
    assert_jacobian_matches_finite_differences(problem)


@cache
def with_planes() -> GlobalRefinement:
    booth, _ = planar_booth()
    initial, _ = recovered(True)
    # A third of the face points the cube-only solve had: the planes must make up for them, and the test is fast.
    params = RefinementParams(holdout_folds=0, max_points_per_face=FAST_POINTS_PER_FACE)
    intrinsics = {serial: INTRINSICS for row in booth.rows for serial in row}
    return refine_global_details(booth.observations, initial, params, intrinsics)


def _field_errors(details: GlobalRefinement, biases: dict[str, float], fields: dict[str, np.ndarray]) -> np.ndarray:
    """Per camera, the RMS over the whole image of the depth error left after its correction (relative)."""
    errors = []
    for serial, state in sorted(details.fit.solution.cameras.items()):
        injected = biases[serial] * (1 + field_basis(GRID) @ fields[serial])
        errors.append(np.sqrt(np.mean((injected * state.correction.factors(GRID) - 1) ** 2)))
    return np.array(errors)


def test_shared_planes_pin_the_depth_field_across_the_whole_image() -> None:
    booth, biases, fields = distorted_booth()
    _, cube_only = recovered(True)
    planes = with_planes()
    solved = planes.fit.solution

    assert len(solved.problem.plane_offsets) == 5 and not cube_only.fit.solution.problem.plane_offsets.size
    with_error, without_error = _field_errors(planes, biases, fields), _field_errors(cube_only, biases, fields)
    assert np.median(with_error) < FIELD_IMPROVEMENT * np.median(without_error), (with_error, without_error)
    errors = ground_truth_errors(
        {s: c.T_reference_from_camera for s, c in solved.cameras.items()}, booth.truth, booth.reference
    )
    assert errors.max_rotation_deg < 0.05 and errors.max_translation_mm < 1.0, errors
    shared = solved.shared_planes()
    normals, offsets = room_planes_world()
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    for plane in shared:
        true = [plane_in_frame(n, d, reference_from_world) for n, d in zip(normals, offsets, strict=True)]
        normal, offset = max(true, key=lambda candidate: candidate[0] @ plane.normal)
        assert np.degrees(np.arccos(min(1.0, normal @ plane.normal))) < 0.1
        assert abs(plane.offset_m - offset) < 0.002
        assert 1.0 < plane.rms_mm < 8.0 and plane.points > 0 and len(plane.serials) >= 4

"""Scene planes: finding the floor and walls in a depth image, grouping them across cameras, the
checks that keep only flat, fixed surfaces (curtains, moved doors, a camera that disagrees), and the
shared planes in the global solve (Jacobian, and the depth field they pin down across the image)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import cache

import cv2
import numpy as np
import pytest
from scipy.linalg import null_space
from scipy.spatial.transform import Rotation

from calibration.camera_model import deproject
from calibration.depth_model import DepthCorrection, field_basis
from calibration.errors import CalibrationError
from calibration.graph_calibration import calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.observation import CubeObservation, FacePlane
from calibration.refinement import (
    CameraState,
    GlobalRefinement,
    RefinementParams,
    build_problem,
    refine_global,
    refine_global_details,
)
from calibration.scene_planes import (
    PlaneCheckParams,
    ScenePlane,
    ScenePlaneParams,
    associate_planes,
    find_scene_planes,
    fit_plane,
    flatness_reason,
    group_planes,
    pixel_uv,
    plane_flatness,
    plane_in_frame,
    screen_planes,
    stereo_noise,
)
from calibration.transforms import invert_transform, make_transform
from tests.calibration.synthetic import ROOM_HALF_M, ROOM_NOISE_AT_1M_M, SyntheticBooth, room_depth, room_planes_world
from tests.calibration.test_depth_model import INTRINSICS, distorted_booth, recovered
from tests.calibration.test_refinement import assert_jacobian_matches_finite_differences

MAX_NORMAL_ERROR_DEG = 0.5  # 2000 points with 3-6 mm noise over metres: the fit is within a few hundredths
MAX_OFFSET_ERROR_M = 0.004
FIELD_IMPROVEMENT = 0.8  # with the walls and floor, the field's error over the whole image drops at least this much
CUBE_WINDOW = (slice(180, 300), slice(350, 500))  # where the cube would be: excluded from the planes
FAST_POINTS_PER_FACE = 100
DENSE_STRIDE, DENSE_SAMPLE = 2, 20_000  # plane points for the solve: ~1/20 of the image's pixels
GRID = np.column_stack([g.ravel() for g in np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 25))])
CURTAIN_WALL = 3  # room_planes_world's wall at +x, seen by the cameras of the two pillars at -x
SENSOR_ERROR_RMS = 0.0015  # relative depth: the hard scenario's smooth error, 1.5x D4xx non-flatness
STEREO_BASELINE_M = 0.055  # D415
DISPARITY_OFFSET_PX = 0.08  # what the SDK's Tare calibration corrects: an error growing as z^2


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


def _wall_hits(
    world_from_camera: np.ndarray, pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel (N, 2): the index of the room plane its ray meets first, the cosine-like product of
    the ray (depth 1) with that plane's normal (negative), the depth there (N,) and the hit point
    (N, 3), world frame."""
    rays = deproject(INTRINSICS, pixels, np.ones(len(pixels))) @ world_from_camera[:3, :3].T
    normals, offsets = room_planes_world()
    along = rays @ normals.T
    with np.errstate(divide="ignore"):
        t = np.where(along < 0, (offsets - normals @ world_from_camera[:3, 3])[None, :] / along, np.inf)
    nearest = t.argmin(axis=1)
    rows = np.arange(len(pixels))
    depth = t[rows, nearest]
    return nearest, along[rows, nearest], depth, world_from_camera[:3, 3] + depth[:, None] * rays


def moved_wall(
    world_from_camera: np.ndarray, displacement: Callable[[np.ndarray], np.ndarray], wall: int = CURTAIN_WALL
) -> Callable[[np.ndarray], np.ndarray]:
    """A ``room_depth`` factor: ``wall``'s surface moved towards the room by ``displacement`` (world
    points (N, 3) -> metres (N,)), a curtain's folds or a door that moved."""

    def factor(pixels: np.ndarray) -> np.ndarray:
        nearest, along, depth, hits = _wall_hits(world_from_camera, pixels)
        on = nearest == wall
        result = np.ones(len(pixels))
        # The ray meets the plane moved by d along its normal at depth t + d / (n . ray), n . ray < 0.
        result[on] = 1 + displacement(hits[on]) / (along[on] * depth[on])
        return result

    return factor


def folds(amplitude_m: float, period_m: float) -> Callable[[np.ndarray], np.ndarray]:
    """A curtain hung along y: vertical folds of ``amplitude_m`` (peak) every ``period_m``."""
    return lambda points: amplitude_m * np.sin(2 * np.pi * points[:, 1] / period_m)


def bow(amplitude_m: float) -> Callable[[np.ndarray], np.ndarray]:
    """A wall or curtain bulging into the room by ``amplitude_m`` in its middle, flat at its ends."""
    return lambda points: amplitude_m * (1 - (points[:, 1] / ROOM_HALF_M[1]) ** 2)


def _pixel_grid() -> np.ndarray:
    rows, columns = np.mgrid[0 : INTRINSICS.height, 0 : INTRINSICS.width]
    return np.column_stack([columns.ravel(), rows.ravel()]).astype(np.float64)


def _sensor_errors(world_from_camera: np.ndarray) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """Depth errors of shapes other than the solver's field, each ``SENSOR_ERROR_RMS`` over the image
    (the disparity offset: what 0.08 px gives, 0.2-0.5 % at 1.5-3 m): factor functions of pixels."""
    size = np.array([INTRINSICS.width - 1, INTRINSICS.height - 1])
    blobs = np.random.default_rng(11).normal(size=(INTRINSICS.height, INTRINSICS.width)).astype(np.float32)
    pattern = cv2.GaussianBlur(blobs, (0, 0), 15.0)
    pattern *= SENSOR_ERROR_RMS / pattern.std()

    def lookup(image: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        return lambda pixels: 1 + image[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]

    def tilt(pixels: np.ndarray) -> np.ndarray:
        return 1 + SENSOR_ERROR_RMS * np.sqrt(3) * (2 * pixels[:, 0] / size[0] - 1)

    def ripple(pixels: np.ndarray) -> np.ndarray:
        return 1 + SENSOR_ERROR_RMS * np.sqrt(2) * np.sin(2 * np.pi * 3 * pixels[:, 0] / size[0] + 0.7)

    def bowl(pixels: np.ndarray) -> np.ndarray:
        radius_sq = np.sum((2 * pixels / size - 1) ** 2, axis=1)
        return 1 + SENSOR_ERROR_RMS * (radius_sq - 2 / 3) / np.sqrt(0.3)

    def disparity_offset(pixels: np.ndarray) -> np.ndarray:
        depth = _wall_hits(world_from_camera, pixels)[2]
        return 1 / (1 + DISPARITY_OFFSET_PX * depth / (INTRINSICS.fx * STEREO_BASELINE_M))

    return {"tilt": tilt, "ripple": ripple, "bowl": bowl, "fixed pattern": lookup(pattern),
            "disparity offset": disparity_offset}


def _views(world_from_camera: np.ndarray, seed: int, factor: Callable[[np.ndarray], np.ndarray] | None = None
           ) -> tuple[ScenePlane, ...]:
    exclude = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    exclude[CUBE_WINDOW] = True
    depth = room_depth(world_from_camera, INTRINSICS, np.random.default_rng(seed), factor)
    return find_scene_planes(depth, INTRINSICS, exclude, ScenePlaneParams(), np.random.default_rng(seed + 1))


def _is_curtain(plane: ScenePlane, world_from_camera: np.ndarray) -> bool:
    normals, _ = room_planes_world()
    normal, _ = plane_in_frame(plane.normal, plane.offset_m, world_from_camera)
    return bool(normals[CURTAIN_WALL] @ normal > 0.9)


def _curtain_cameras() -> list[str]:
    booth, _, _ = distorted_booth()
    return [s for s, pose in booth.world_from_camera.items() if any(_is_curtain(p, pose) for p in _views(pose, 0))]


def _stereo_faces(rng: np.random.Generator, coefficient: float) -> tuple[FacePlane, FacePlane, FacePlane]:
    """Three 24 cm cube faces 1.4-1.6 m away whose depth noise is ``coefficient`` z^2 (1/m), as the
    room's: a stereo camera's noise on its cube."""
    faces = []
    places = (([0, 0, -1], [0, 0, 1.4]), ([0.6, 0, -0.8], [0.3, 0.1, 1.6]), ([0, 0.6, -0.8], [0, 0.3, 1.6]))
    for normal, centre in places:
        normal = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
        points = np.asarray(centre) + rng.uniform(-0.12, 0.12, (500, 2)) @ null_space(normal[None, :]).T
        points = points * (1 + coefficient * points[:, 2:] * rng.normal(size=(500, 1)))  # along the ray
        faces.append(FacePlane(normal, points.mean(axis=0), points, 0.0))
    return faces[0], faces[1], faces[2]


def _observation_with(
    serial: str, position: str, planes: tuple[ScenePlane, ...], booth: SyntheticBooth
) -> CubeObservation:
    """An observation of ``serial`` carrying ``planes``, its cube faces as noisy as the room's depth."""
    first = next(o for o in booth.observations if o.serial == serial)
    faces = _stereo_faces(np.random.default_rng(len(planes)), ROOM_NOISE_AT_1M_M)
    return replace(first, position=position, faces=faces, scene_planes=planes)


def test_flat_walls_pass_through_sensor_errors_of_other_shapes() -> None:
    """What the sensor's own error does to a flat wall (every shape, 1.5x D4xx non-flatness) passes."""
    booth, _, _ = distorted_booth()
    check = PlaneCheckParams()
    worst_ratio = worst_structure = 0.0
    for seed, serial in enumerate([booth.rows[0][0], booth.rows[1][1], booth.rows[2][2], booth.rows[1][3]]):
        pose = booth.world_from_camera[serial]
        for name, error in _sensor_errors(pose).items():
            planes = _views(pose, 10 * seed, error)
            assert planes, (serial, name)
            for plane in planes:
                flatness = plane_flatness(plane, ROOM_NOISE_AT_1M_M)
                assert flatness_reason(flatness, check) is None, (serial, name, flatness)
                worst_ratio = max(worst_ratio, flatness.noise_ratio)
                worst_structure = max(worst_structure, flatness.structure)
    assert worst_ratio < 0.6 * check.max_noise_ratio and worst_structure < 0.8 * check.max_structure


@pytest.mark.parametrize("shape", [folds(0.025, 0.2), folds(0.04, 0.5), bow(0.04)], ids=["folds", "deep", "bow"])
def test_a_curtain_is_not_a_plane(shape: Callable[[np.ndarray], np.ndarray]) -> None:
    """Folds 5 cm peak to peak every 20 cm (the virtual booth's curtain), deeper and wider ones, and a
    4 cm bulge: each view of it fails, the flat walls and floor beside it pass."""
    booth, _, _ = distorted_booth()
    seen = 0
    for seed, serial in enumerate(_curtain_cameras()):
        pose = booth.world_from_camera[serial]
        planes = _views(pose, seed, moved_wall(pose, shape))
        observation = _observation_with(serial, "p", planes, booth)
        screening = screen_planes([observation], {serial: np.eye(4)}, {}, min_cameras=1)
        kept = [p for group in screening.groups for p in group.get(serial, [])]
        assert not any(_is_curtain(p, pose) for p in kept), (serial, [r.reason for r in screening.rejected])
        assert any(not _is_curtain(p, pose) for p in kept)  # the flat walls and floor stay
        assert all(r.reason.startswith("not flat") for r in screening.rejected)
        seen += any(_is_curtain(p, pose) for p in planes)
    assert seen >= 4  # RANSAC did find the curtain as a plane in most views: the check had work


def test_stereo_noise_is_measured_on_the_cube_faces() -> None:
    coefficient = 0.002  # 1/m: 2 mm at 1 m
    booth, _, _ = distorted_booth()
    observation = replace(booth.observations[0], faces=_stereo_faces(np.random.default_rng(4), coefficient))
    assert stereo_noise([observation])[observation.serial] == pytest.approx(coefficient, rel=0.05)


def test_a_wall_that_moved_between_captures_is_left_out() -> None:
    booth, _, _ = distorted_booth()
    serial = _curtain_cameras()[0]
    pose = booth.world_from_camera[serial]
    shift = 0.03  # a curtain pulled 3 cm, a door ajar
    moved = moved_wall(pose, lambda points: np.full(len(points), shift))
    views = [_views(pose, seed) for seed in range(3)] + [_views(pose, 3, moved)]
    observations = [_observation_with(serial, f"p{k}", planes, booth) for k, planes in enumerate(views)]
    screening = screen_planes(observations, {serial: np.eye(4)}, {}, min_cameras=1)
    (report,) = screening.rejected
    assert report.observations == 1 and report.serials == (serial,) and report.reason.startswith("moved between")
    assert f"/ {shift * 1000:.0f} mm" in report.reason
    kept = sum(len(group[serial]) for group in screening.groups)
    assert kept == sum(len(planes) for planes in views) - 1
    # Two views that disagree: neither can be trusted.
    both = screen_planes(observations[2:], {serial: np.eye(4)}, {}, min_cameras=1)
    assert sum(r.observations for r in both.rejected) == 2


def test_a_camera_whose_view_disagrees_is_left_out_and_pose_errors_are_allowed() -> None:
    booth, _, _ = distorted_booth()
    serials = _curtain_cameras()
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    rng = np.random.default_rng(9)
    # Starting poses as far off as the rigid + scale solution gets: 0.3 deg and 10 mm.
    poses = {}
    for serial in serials:
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(np.radians(0.3) * axis / np.linalg.norm(axis)).as_matrix()
        offset = rng.normal(size=3)
        poses[serial] = make_transform(turn, 0.01 * offset / np.linalg.norm(offset)) @ reference_from_world @ (
            booth.world_from_camera[serial])
    odd = serials[0]
    observations = []
    for seed, serial in enumerate(serials):
        pose = booth.world_from_camera[serial]
        factor = moved_wall(pose, lambda p: np.full(len(p), 0.08)) if serial == odd else None  # glass, a mirror
        observations.append(_observation_with(serial, "p", _views(pose, seed, factor), booth))
    screening = screen_planes(observations, poses, {})
    (report,) = screening.rejected
    assert report.serials == (odd,) and report.reason.startswith("cameras disagree"), report.reason
    wall = [g for g in screening.groups if any(_is_curtain(p, booth.world_from_camera[s]) for s, ps in g.items()
                                               for p in ps)]
    assert len(wall) == 1 and sorted(wall[0]) == sorted(serials[1:])
    assert any(odd in group for group in screening.groups)  # its other planes stay
    # Without the odd camera nothing is left out: 0.3 deg / 10 mm pose errors are within the allowance.
    honest = screen_planes(observations[1:], poses, {})
    assert honest.rejected == ()
    assert any(sorted(group) == sorted(serials[1:]) for group in honest.groups)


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


def test_the_solve_leaves_a_curtain_out_and_says_so() -> None:
    """The planar booth with a curtain bulging 4 cm instead of one wall: every view of it is reported
    and left out, the other planes are used and the accuracy holds. (Used, it cost 0.163 deg /
    4.10 mm worst camera, against 0.029 / 0.86 left out and 0.030 / 0.76 with the flat wall.)"""
    booth, _ = planar_booth()
    _, biases, fields = distorted_booth()
    curtained = set(_curtain_cameras())
    exclude = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    exclude[CUBE_WINDOW] = True
    params = ScenePlaneParams(sample_points=DENSE_SAMPLE, max_points_per_plane=RefinementParams().max_points_per_plane)
    rng = np.random.default_rng(8)
    with_curtain = {}
    for serial in curtained:
        pose = booth.world_from_camera[serial]
        curtain = moved_wall(pose, bow(0.04))

        def factor(pixels: np.ndarray, serial: str = serial, curtain: Callable = curtain) -> np.ndarray:
            own_error = biases[serial] * (1 + field_basis(pixel_uv(pixels, INTRINSICS)) @ fields[serial])
            return own_error * curtain(pixels)

        depth = room_depth(pose, INTRINSICS, rng, factor, stride=DENSE_STRIDE)
        with_curtain[serial] = find_scene_planes(depth, INTRINSICS, exclude, params, rng)
    observations = tuple(replace(o, scene_planes=with_curtain[o.serial]) if o.scene_planes and o.serial in curtained
                         else o for o in booth.observations)
    initial, _ = recovered(True)
    intrinsics = {serial: INTRINSICS for row in booth.rows for serial in row}
    result = refine_global(observations, initial, booth.rows,
                           RefinementParams(holdout_folds=0, max_points_per_face=FAST_POINTS_PER_FACE), intrinsics)

    assert result.rejected_planes and all(r.reason.startswith("not flat") for r in result.rejected_planes)
    assert "folds or steps" in result.rejected_planes[0].reason
    reported = {serial for r in result.rejected_planes for serial in r.serials}
    seen = {s for s in curtained if any(_is_curtain(plane, booth.world_from_camera[s]) for plane in with_curtain[s])}
    assert reported == seen
    normals, _ = room_planes_world()
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    curtain_normal = reference_from_world[:3, :3] @ normals[CURTAIN_WALL]
    assert all(report.normal @ curtain_normal > 0.99 for report in result.rejected_planes)
    assert not any(plane.normal @ curtain_normal > 0.99 for plane in result.scene_planes)
    assert len(result.scene_planes) == len(with_planes().fit.solution.problem.plane_offsets) - 1
    errors = ground_truth_errors(result.transforms, booth.truth, booth.reference)
    assert errors.max_rotation_deg < 0.05 and errors.max_translation_mm < 1.0, errors

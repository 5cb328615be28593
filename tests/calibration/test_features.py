"""End-to-end feature extraction on seeded ray-cast RGB-D bursts of a green cube."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.camera_model import Distortion, Intrinsics, deproject
from calibration.features import (
    REFERENCE_FOCAL_PX,
    FeatureParams,
    for_focal_length,
    observe_cube,
    observe_cube_with_diagnostics,
)
from calibration.observation import CUBE_EDGE_M, FACE_NORMALS_CUBE, CubeObservation, RejectedObservation
from calibration.point_cloud import PointCloudParams, cube_point_cloud, median_depth
from calibration.rgbd import RGBDFrame
from calibration.transforms import apply_transform, invert_transform, make_transform

DEPTH_SCALE = 0.001  # D4xx default: 1 mm per unit
GREEN = np.array([40, 170, 70], dtype=np.uint8)
GREY = np.array([120, 120, 120], dtype=np.uint8)
WALL_DEPTH_M = 2.8  # a grey booth wall behind everything
BASELINE_M = 0.015  # colour sensor 15 mm along x from the depth sensor (D415-like)
DEPTH = Intrinsics(640, 480, 385.0, 385.0, 321.5, 238.7)
COLOR = Intrinsics(
    848, 480, 610.0, 610.0, 425.0, 242.0, Distortion.INVERSE_BROWN_CONRADY, (0.05, -0.1, 0.001, 0.0, 0.03)
)
CORNER_TO_CAMERA = Rotation.align_vectors([[0.0, 0.0, -1.0]], [[1.0, 1.0, 1.0]])[0]  # cube corner faces the camera


@dataclasses.dataclass(frozen=True, slots=True)
class Box:
    """An oriented box in the depth camera's frame: ``depth_from_box`` (4, 4), half sizes (3,) m."""

    depth_from_box: np.ndarray
    half_m: np.ndarray
    color: np.ndarray


def raycast(
    intrinsics: Intrinsics, camera_from_depth: np.ndarray, boxes: Sequence[Box]
) -> tuple[np.ndarray, np.ndarray]:
    """Depth along z (H, W) metres (inf = miss) and index (H, W) of the box hit (-1 = none).

    Rays come from the library's own deprojection, so the lens model matches what segmentation uses.
    """
    u, v = intrinsics.pixel_grid()
    pixels = np.column_stack([u.ravel(), v.ravel()])
    rays = deproject(intrinsics, pixels, np.ones(len(pixels))).reshape(*u.shape, 3)  # z = 1: t is the depth
    depth = np.full(u.shape, np.inf)
    index = np.full(u.shape, -1)
    for k, box in enumerate(boxes):
        box_from_camera = invert_transform(camera_from_depth @ box.depth_from_box)
        origin = box_from_camera[:3, 3]
        direction = rays @ box_from_camera[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-box.half_m - origin) / direction, (box.half_m - origin) / direction
        near = np.nanmax(np.minimum(t1, t2), axis=-1)
        far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (far >= near) & (near > 0) & (near < depth)
        depth[hit], index[hit] = near[hit], k
    return depth, index


def render_burst(
    boxes: Sequence[Box], rng: np.random.Generator, frames: int = 3, noise_m: float = 0.001, color: bool = True
) -> list[RGBDFrame]:
    """A burst of RGBD frames of the boxes in front of a wall, with Gaussian depth noise."""
    color_from_depth = make_transform(np.eye(3), [-BASELINE_M, 0.0, 0.0])
    depth_m, _ = raycast(DEPTH, np.eye(4), boxes)
    depth_m = np.minimum(depth_m, WALL_DEPTH_M)
    _, color_index = raycast(COLOR, color_from_depth, boxes)
    palette = np.array([box.color for box in boxes] + [GREY])
    color_rgb = palette[color_index]  # index -1 picks the wall's grey
    burst = []
    for number in range(frames):
        noisy = depth_m + rng.normal(0.0, noise_m, depth_m.shape)
        raw = np.rint(noisy / DEPTH_SCALE).astype(np.uint16)
        burst.append(
            RGBDFrame(
                serial="213622070101",
                depth_raw=raw,
                depth_scale=DEPTH_SCALE,
                depth_intrinsics=DEPTH,
                color_rgb=color_rgb if color else None,
                color_intrinsics=COLOR if color else None,
                color_from_depth=color_from_depth,
                depth_frame_number=number,
            )
        )
    return burst


def cube_box(depth_from_cube: np.ndarray, edge_m: float = CUBE_EDGE_M, color: np.ndarray = GREEN) -> Box:
    return Box(depth_from_cube, np.full(3, edge_m / 2), color)


def corner_view(rng: np.random.Generator, distance_m: float = 1.1, max_tilt_deg: float = 12.0) -> np.ndarray:
    """A cube pose (4, 4) showing three faces, turned up to ``max_tilt_deg`` from the symmetric corner view."""
    axis = rng.normal(size=3)
    tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0.0, max_tilt_deg)))
    rotation = tilt * CORNER_TO_CAMERA
    return make_transform(rotation, [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), distance_m])


def pose_errors(observation: CubeObservation, depth_from_cube: np.ndarray) -> tuple[float, float]:
    """Worst face-normal angle (deg, faces compared as sets: the cube's symmetries) and centre error (m)."""
    truth = FACE_NORMALS_CUBE @ depth_from_cube[:3, :3].T
    estimated = observation.camera_from_cube[:3, :3].T  # rows: the fitted +x, +y, +z normals
    angles = np.degrees(np.arccos(np.clip((estimated @ truth.T).max(axis=1), -1.0, 1.0)))
    return float(angles.max()), float(np.linalg.norm(observation.camera_from_cube[:3, 3] - depth_from_cube[:3, 3]))


def test_observe_cube_recovers_pose() -> None:
    rng = np.random.default_rng(7)
    depth_from_cube = corner_view(rng)
    observation = observe_cube(render_burst([cube_box(depth_from_cube)], rng), "height-1")
    assert isinstance(observation, CubeObservation), observation
    angle_deg, centre_m = pose_errors(observation, depth_from_cube)
    assert angle_deg < 0.3
    assert centre_m < 0.002
    assert observation.serial == "213622070101" and observation.position == "height-1"
    assert 0.5 < observation.quality <= 1.0
    normals = observation.camera_from_cube[:3, :3]
    assert np.cross(normals[:, 0], normals[:, 1]) @ normals[:, 2] > 0.999  # right-handed


def test_observe_cube_ignores_grey_tripod() -> None:
    rng = np.random.default_rng(8)
    depth_from_cube = corner_view(rng, max_tilt_deg=6.0)
    down = depth_from_cube[:3, :3] @ np.array([0.0, 0.0, -1.0])  # the hidden -z face rests on the column
    column_centre = depth_from_cube[:3, 3] + down * (CUBE_EDGE_M / 2 + 0.4)
    column = Box(make_transform(depth_from_cube[:3, :3], column_centre), np.array([0.02, 0.02, 0.4]), GREY)
    observation = observe_cube(render_burst([cube_box(depth_from_cube), column], rng), "p")
    assert isinstance(observation, CubeObservation), observation
    angle_deg, centre_m = pose_errors(observation, depth_from_cube)
    assert angle_deg < 0.3 and centre_m < 0.002


def test_observe_cube_applies_depth_scale_factor() -> None:
    rng = np.random.default_rng(9)
    depth_from_cube = corner_view(rng)
    scale = 1.01
    shrunk = make_transform(depth_from_cube[:3, :3], depth_from_cube[:3, 3] / scale)
    frames = render_burst([cube_box(shrunk, CUBE_EDGE_M / scale)], rng)
    observation = observe_cube(frames, "p", depth_scale_factor=scale)
    assert isinstance(observation, CubeObservation), observation
    assert pose_errors(observation, depth_from_cube)[1] < 0.003


def test_diagnostics_report_stages_and_timings() -> None:
    rng = np.random.default_rng(10)
    frames = render_burst([cube_box(corner_view(rng))], rng)
    ticks = iter(range(100))
    diagnostics = observe_cube_with_diagnostics(frames, "p", clock=lambda: float(next(ticks)))
    assert isinstance(diagnostics.result, CubeObservation)
    assert diagnostics.mask is not None and diagnostics.mask.found
    assert diagnostics.cloud is not None and diagnostics.faces is not None
    assert list(diagnostics.timings_s) == ["median", "segment", "cloud", "faces", "cube", "planes"]
    assert all(seconds == 1.0 for seconds in diagnostics.timings_s.values())
    assert observe_cube_with_diagnostics(frames, "p").timings_s == {}


def _reason(frames: Sequence[RGBDFrame], params: FeatureParams | None = None) -> str:
    result = observe_cube(frames, "p", params=params)
    assert isinstance(result, RejectedObservation), result
    return result.reason


def test_rejects_without_colour_stream() -> None:
    rng = np.random.default_rng(11)
    assert _reason(render_burst([cube_box(corner_view(rng))], rng, color=False)) == "no colour stream"


def test_rejects_without_cube() -> None:
    rng = np.random.default_rng(12)
    assert "no green pixels" in _reason(render_burst([cube_box(corner_view(rng), color=GREY)], rng))


def test_rejects_small_cube_for_too_few_points() -> None:
    rng = np.random.default_rng(13)
    frames = render_burst([cube_box(corner_view(rng, distance_m=2.6), edge_m=0.1)], rng)
    # A 100 mm cube where booth.toml says 250 mm is not the cube at all; in a booth of 100 mm cubes it
    # is, but at 2.6 m this camera (385 px focal length) gives too few points.
    assert "too small for the 250 mm cube" in _reason(frames)
    small = observe_cube(frames, "p", edge_m=0.1)
    assert isinstance(small, RejectedObservation)
    limit = for_focal_length(FeatureParams(), DEPTH.fx).cube.min_points
    assert small.reason.startswith("too few cube points (") and small.reason.endswith(f" < {limit})")


def test_point_count_thresholds_follow_the_cameras_focal_length() -> None:
    """A cube's image grows with the focal length squared: the same distance and visibility give a
    quarter of the points at half the resolution, so the thresholds take a quarter too."""
    params = FeatureParams()
    assert for_focal_length(params, REFERENCE_FOCAL_PX) == params
    half = for_focal_length(params, REFERENCE_FOCAL_PX / 2)
    assert half.cube.min_points == round(params.cube.min_points / 4)
    assert half.segmentation.min_blob_px == round(params.segmentation.min_blob_px / 4)
    assert half.faces.min_cluster_points == round(params.faces.min_cluster_points / 4)
    assert half.cube.max_rms_m == params.cube.max_rms_m  # metres stay metres


def level_view(rng: np.random.Generator) -> np.ndarray:
    """A cube pose (4, 4) level with the camera, looking at a vertical edge: two side faces."""
    turn = Rotation.from_euler("zxy", [rng.uniform(-5, 5), rng.uniform(-4, 4), rng.uniform(25, 65)], degrees=True)
    return make_transform(turn, [rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0.9, 1.3)])


@pytest.mark.parametrize("seed", range(8))
def test_a_level_camera_sees_two_faces_and_the_outline_places_the_cube_along_their_edge(seed: int) -> None:
    rng = np.random.default_rng(seed)
    depth_from_cube = level_view(rng)
    observation = observe_cube(render_burst([cube_box(depth_from_cube)], rng), "p")
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 2 and observation.pose_known
    angle_deg, centre_m = pose_errors(observation, depth_from_cube)
    # Measured over these seeds (640 x 480, 1 mm noise, segmentation's 2 px erosion): at most
    # 0.016 deg, and 0.81 mm off along the edge, against a sigma of 1.3-1.4 mm.
    assert angle_deg < 0.025
    assert centre_m < 0.0012
    assert centre_m < observation.edge_centre_sigma_m < 0.002


@pytest.mark.parametrize("above_m", [0.20, 0.21, 0.22, 0.23])
def test_looking_up_at_a_grazing_bottom_face_the_outline_ends_differ(above_m: float) -> None:
    # The cube above the camera: its bottom face is turned 4-5 deg towards it, too thin to count as
    # a face, so the side faces reach the bottom edge while their top end is a silhouette.
    rng = np.random.default_rng(3)
    depth_from_cube = make_transform(Rotation.from_euler("y", 40, degrees=True), [0.0, -above_m, 1.1])
    observation = observe_cube(render_burst([cube_box(depth_from_cube)], rng), "p")
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 2 and observation.pose_known
    # Measured: 0.4-1.3 mm off along the edge (8 mm without the ends' insets), sigma 2.0-2.7 mm.
    assert pose_errors(observation, depth_from_cube)[1] < 0.002
    assert 0.0017 < observation.edge_centre_sigma_m < 0.004


def test_an_occluded_outline_keeps_the_planes_and_drops_the_centre_along_the_edge() -> None:
    rng = np.random.default_rng(14)
    depth_from_cube = make_transform(Rotation.from_euler("y", 45, degrees=True), [0.0, 0.0, 1.1])
    plank = Box(make_transform(np.eye(3), [0.0, -0.095, 0.8]), np.array([0.3, 0.03, 0.01]), GREY)  # hides the top
    observation = observe_cube(render_burst([cube_box(depth_from_cube), plank], rng), "p")
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 2
    assert not observation.pose_known and observation.edge_centre_sigma_m == np.inf
    truth = FACE_NORMALS_CUBE @ depth_from_cube[:3, :3].T
    for face in observation.faces:  # each face's plane is still right
        normal = truth[np.argmax(truth @ face.normal)]
        assert np.degrees(np.arccos(min(1.0, normal @ face.normal))) < 0.05
        assert abs(normal @ (face.centroid - depth_from_cube[:3, 3]) - CUBE_EDGE_M / 2) < 0.0005


def test_one_face_seen_square_on_is_a_partial_view() -> None:
    rng = np.random.default_rng(19)
    face_on = make_transform(Rotation.from_euler("yz", [5, 30], degrees=True), [0.0, 0.0, 1.0])
    observation = observe_cube(render_burst([cube_box(face_on)], rng), "p")
    assert isinstance(observation, CubeObservation), observation
    assert len(observation.faces) == 1 and not observation.pose_known
    face = observation.faces[0]
    normal = face_on[:3, 2] * -1  # the cube's -z face looks at the camera
    assert np.degrees(np.arccos(min(1.0, normal @ face.normal))) < 0.05
    assert abs(normal @ (face.centroid - face_on[:3, 3]) - CUBE_EDGE_M / 2) < 0.0005


def test_rejects_malformed_and_mixed_bursts() -> None:
    rng = np.random.default_rng(15)
    frames = render_burst([cube_box(corner_view(rng))], rng)
    assert _reason([]) == "no frames"
    other = dataclasses.replace(frames[1], serial="213622070102")
    assert _reason([frames[0], other]).startswith("frames from different cameras")
    cropped = dataclasses.replace(frames[1], depth_raw=frames[1].depth_raw[:-1])
    assert _reason([frames[0], cropped]).startswith("median depth: frames differ")
    assert _reason([cropped]).startswith("segmentation: depth image")


@pytest.mark.parametrize("seed", [0, 1])
def test_observe_cube_is_reproducible(seed: int) -> None:
    rng = np.random.default_rng(16)
    frames = render_burst([cube_box(corner_view(rng))], rng)
    first, second = observe_cube(frames, "p", seed=seed), observe_cube(frames, "p", seed=seed)
    assert isinstance(first, CubeObservation) and isinstance(second, CubeObservation)
    np.testing.assert_array_equal(first.camera_from_cube, second.camera_from_cube)


def test_observation_points_lie_on_model_faces() -> None:
    rng = np.random.default_rng(17)
    depth_from_cube = corner_view(rng)
    observation = observe_cube(render_burst([cube_box(depth_from_cube)], rng), "p")
    assert isinstance(observation, CubeObservation)
    local = apply_transform(invert_transform(observation.camera_from_cube), observation.points)
    assert np.all(np.abs(local) <= CUBE_EDGE_M / 2 + 0.01)
    assert observation.rms_m < 0.002


def _depth_frame(depth_raw: np.ndarray) -> RGBDFrame:
    intrinsics = Intrinsics(depth_raw.shape[1], depth_raw.shape[0], 100.0, 100.0, 1.0, 0.5)
    return RGBDFrame("cam", depth_raw.astype(np.uint16), DEPTH_SCALE, intrinsics, None, None, np.eye(4))


def test_median_depth_ignores_missing_and_saturated_values() -> None:
    burst = np.array(
        [
            [[1000, 0, 0, 2000], [7, 65535, 500, 0]],
            [[1010, 0, 1200, 2001], [9, 3000, 65535, 0]],
            [[1030, 0, 0, 2003], [8, 3002, 501, 0]],
            [[1020, 0, 0, 0], [0, 3004, 502, 0]],
        ]
    )
    frames = [_depth_frame(image) for image in burst]
    # A pixel seen in only one of four frames is flicker; an even count averages the middle two.
    expected = np.array([[1015, 0, 0, 2001], [8, 3002, 501, 0]], dtype=np.uint16)
    np.testing.assert_array_equal(median_depth(frames), expected)
    np.testing.assert_array_equal(median_depth(frames, min_valid_fraction=0.0)[0, 2], 1200)
    assert median_depth(frames[:1])[1, 1] == 0


def test_cube_point_cloud_normals_face_the_camera() -> None:
    rng = np.random.default_rng(18)
    frame = render_burst([cube_box(corner_view(rng))], rng, frames=1)[0]
    mask = frame.depth_m < 2.0
    full = cube_point_cloud(frame, mask, params=PointCloudParams(voxel_size_m=None))
    assert len(full) == full.mask_pixels == np.count_nonzero(mask & (frame.depth_raw > 0))
    np.testing.assert_allclose(np.linalg.norm(full.normals, axis=1), 1.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", full.normals, -full.points) > 0)
    coarse = cube_point_cloud(frame, mask, params=PointCloudParams(voxel_size_m=0.01))
    assert len(coarse) < len(full) / 3
    scaled = cube_point_cloud(frame, mask, depth_scale_factor=1.01, params=PointCloudParams(voxel_size_m=None))
    np.testing.assert_allclose(scaled.points, full.points * 1.01)

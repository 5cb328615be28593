"""The virtual booth: scenarios, layout, exact ground truth and realistic sensor faults."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.camera_model import deproject, project
from calibration.observation import FACE_NORMALS_CUBE
from calibration.transforms import apply_transform, check_transform, invert_transform
from cameras.errors import CameraError, ScenarioError
from cameras.recording import Recording
from cameras.virtual_booth import (
    Material,
    VirtualBooth,
    available_scenarios,
    build_booth,
    load_scenario,
    render_recording,
    render_surfaces,
    render_true_depth_image_m,
    render_true_depth_m,
)
from cameras.virtual_booth.layout import (
    Curtain,
    Cylinder,
    face_cosines,
    fixed_pattern,
    gloss_map,
    planckian_rgb,
    smooth_error_field,
    white_balance_gain,
)
from cameras.virtual_booth.render import STEREO_BASELINE_M, srgb_decode, srgb_encode
from cameras.virtual_booth.scenario import ColorEffects, DepthError, Occlusion, Scenario, Walls

SEED = 7
TRUTH_TOLERANCE_M = 1e-6
OPENCV_GREEN = (35, 85)  # hue range (OpenCV half-degrees) the segmentation accepts as green
SATURATION_MIN = 60  # below this the segmentation calls a pixel grey
FACE_INSET_M = 0.03  # a test point this far inside a face's edges is never on a silhouette
SHARED_FACE_COS = 0.3  # a face both cameras see clearly
FLAT_RANGE_M = 0.01  # a 5x5 true-depth range below this is a smooth surface (no flying pixels)
DEPTH_STEP_M = 0.1  # a 3x3 true-depth range above this is a depth step between two surfaces
SMALL = np.ones((3, 3), np.uint8)


@pytest.fixture(scope="module")
def quick() -> VirtualBooth:
    return build_booth(load_scenario("quick"), SEED)


@pytest.fixture(scope="module")
def standard() -> VirtualBooth:
    return build_booth(load_scenario("standard"), SEED)


@pytest.fixture(scope="module")
def hard() -> VirtualBooth:
    return build_booth(load_scenario("hard"), SEED)


# --------------------------------------------------------------------------------------------
# Scenarios


def test_bundled_scenarios_load() -> None:
    assert {"hard", "quick", "standard", "depth_shapes"} <= set(available_scenarios())
    for name in available_scenarios():
        assert load_scenario(name).name == name
    standard = load_scenario("standard")
    assert (standard.rows, standard.cameras_per_row) == (3, 4)
    assert (standard.depth.width, standard.depth.height, standard.frames_per_position) == (848, 480, 3)
    assert len(standard.cube.heights_m) == 6 and standard.cube.captures_per_height == 4
    quick = load_scenario("quick")
    assert (quick.name, quick.depth.width, quick.depth.height) == ("quick", 424, 240)
    assert quick.noise == dataclasses.replace(standard.noise, hole_blob_px=5.0)
    hard = load_scenario("hard")
    assert hard.hard.distractor and hard.hard.occluders > 0 and hard.hard.missing_fraction > 0
    assert hard.noise.depth_scale_bias_max == pytest.approx(0.01)


def test_unknown_scenario_lists_available() -> None:
    with pytest.raises(ScenarioError, match=r"unknown scenario 'nope'; available: " + ", ".join(available_scenarios())):
        load_scenario("nope")


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_invalid_field_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path, "bad.toml", 'base = "quick"\n[depth]\nwidth = 0\n')
    with pytest.raises(ScenarioError, match=r"scenario bad\.toml: field 'depth\.width': must be > 0"):
        load_scenario(path)


def test_a_number_that_is_not_finite_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path, "nan.toml", 'base = "quick"\n[depth]\nhfov_deg = nan\n')
    with pytest.raises(ScenarioError, match=r"field 'depth\.hfov_deg': .*finite"):
        load_scenario(path)


def test_unknown_field_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path, "typo.toml", 'base = "standard"\n[noise]\nhole_fractoin = 0.1\n')
    with pytest.raises(ScenarioError, match=r"field 'noise\.hole_fractoin': unknown field"):
        load_scenario(path)


def test_cross_field_error_is_named(tmp_path: Path) -> None:
    path = _write(tmp_path, "rows.json", json.dumps({"base": "standard", "row_heights_m": [1.8, 1.0]}))
    with pytest.raises(ScenarioError, match=r"field 'row_heights_m': must give one height per row"):
        load_scenario(path)


def test_override_file_inherits_its_base(tmp_path: Path) -> None:
    path = _write(tmp_path, "mine.json", json.dumps({"base": "standard", "cube": {"heights_m": [0.8, 1.5]}}))
    scenario = load_scenario(path)
    assert scenario.name == "mine" and scenario.cube.heights_m == (0.8, 1.5)
    assert scenario.depth == load_scenario("standard").depth


# --------------------------------------------------------------------------------------------
# Layout and ground truth


def test_booth_is_deterministic_for_a_seed(quick: VirtualBooth) -> None:
    again = build_booth(quick.scenario, SEED)
    assert json.dumps(again.ground_truth()) == json.dumps(quick.ground_truth())
    other = build_booth(quick.scenario, SEED + 1)
    assert not np.allclose(other.cameras[0].world_from_depth, quick.cameras[0].world_from_depth)


def test_serials_rows_and_names(quick: VirtualBooth) -> None:
    assert quick.rows[0] == ("213622070101", "213622070102", "213622070103", "213622070104")
    assert quick.rows[2][3] == "213622070304" and quick.reference_serial == "213622070101"
    camera = quick.camera("213622070203")
    assert (camera.row, camera.col, camera.device.name) == (2, 3, "Intel RealSense D415")
    assert [p.name for p in quick.positions][:3] == ["h01-c1", "h01-c2", "h02-c1"]
    with pytest.raises(CameraError, match="no camera"):
        quick.camera("000")
    with pytest.raises(CameraError, match="no position"):
        quick.position("h99-c9")


def test_cameras_are_portrait_d415s_aimed_at_the_axis(standard: VirtualBooth) -> None:
    for camera in standard.cameras:
        pose = check_transform(camera.world_from_depth)
        # portrait: image columns run down the world, image rows stay level
        assert pose[2, 0] < -0.5 and abs(pose[2, 1]) < np.sin(np.radians(standard.scenario.perturbation.angle_deg))
        forward, centre = pose[:3, 2], pose[:3, 3]
        to_axis = -centre[:2] / np.linalg.norm(centre[:2])
        assert forward[:2] @ to_axis / np.linalg.norm(forward[:2]) > np.cos(np.radians(10))
        assert 60 < camera.depth_intrinsics.horizontal_fov_deg < 70
        depth_from_color = invert_transform(check_transform(camera.color_from_depth))
        assert depth_from_color[:3, 3] == pytest.approx([0.015, 0, 0])


def test_ground_truth_is_json_and_consistent(quick: VirtualBooth) -> None:
    truth = json.loads(json.dumps(quick.ground_truth()))
    reference = truth["reference_camera"]
    assert reference == quick.reference_serial and truth["cube_edge_m"] == 0.25
    assert np.allclose(truth["T_reference_from_camera"][reference], np.eye(4))
    for camera in quick.cameras:
        world_from_reference = np.array(truth["T_world_from_camera"][reference])
        expected = world_from_reference @ np.array(truth["T_reference_from_camera"][camera.serial])
        assert np.allclose(expected, truth["T_world_from_camera"][camera.serial], atol=1e-12)
        assert truth["depth_scale_true"][camera.serial] * camera.depth_scale_bias == pytest.approx(1.0)
    assert set(truth["T_world_from_cube"]) == {p.name for p in quick.positions}


def _shared_face_point(booth: VirtualBooth, serials: tuple[str, str], position_name: str) -> np.ndarray:
    """A world point (3,) inside a face both cameras see clearly, away from its edges."""
    world_from_cube = booth.position(position_name).world_from_cube
    half = booth.scenario.cube.edge_m / 2
    cosines = [
        face_cosines(invert_transform(booth.camera(s).world_from_depth) @ world_from_cube, 2 * half) for s in serials
    ]
    face = int(np.argmax(np.minimum(*cosines)))
    assert min(cosines[0][face], cosines[1][face]) > SHARED_FACE_COS
    normal = FACE_NORMALS_CUBE[face]
    inside = (half - FACE_INSET_M) * np.where(normal == 0, [1.0, -1.0, 1.0], 0.0)
    return apply_transform(world_from_cube, (normal * half + inside)[None])[0]


def test_true_depth_matches_ground_truth(quick: VirtualBooth) -> None:
    truth = quick.ground_truth()
    serials = ("213622070101", "213622070201")  # same pillar, rows 1 and 2: they share side faces
    position = next(p for p, seen in truth["three_face_views"].items() if set(serials) <= set(seen))
    point_world = _shared_face_point(quick, serials, position)
    in_reference = []
    for serial in serials:
        camera = quick.camera(serial)
        point_camera = apply_transform(
            invert_transform(np.array(truth["T_world_from_camera"][serial])), point_world[None]
        )
        pixel = project(camera.depth_intrinsics, point_camera)
        assert render_true_depth_m(quick, serial, position, pixel)[0] == pytest.approx(
            point_camera[0, 2], abs=TRUTH_TOLERANCE_M
        )
        in_reference.append(apply_transform(np.array(truth["T_reference_from_camera"][serial]), point_camera)[0])
    assert np.linalg.norm(in_reference[0] - in_reference[1]) < TRUTH_TOLERANCE_M


def test_rendered_depth_agrees_with_exact_truth(quick: VirtualBooth) -> None:
    serial, position = "213622070304", "h03-c1"
    image_m = render_true_depth_image_m(quick, serial, position)
    rng = np.random.default_rng(SEED)
    pixels = np.column_stack([rng.integers(0, 424, 2000), rng.integers(0, 240, 2000)])
    exact_m = render_true_depth_m(quick, serial, position, pixels)
    difference = np.abs(image_m[pixels[:, 1], pixels[:, 0]] - exact_m)
    assert np.median(difference) < 1e-6 and np.mean(difference < 1e-5) > 0.99  # float32 rays; edges may flip


def test_every_camera_sees_three_faces_and_rows_share_positions(standard: VirtualBooth) -> None:
    views = standard.ground_truth()["three_face_views"]
    for camera in standard.cameras:
        assert sum(camera.serial in seen for seen in views.values()) >= 12, camera.serial
    for upper, lower in zip(standard.rows, standard.rows[1:], strict=False):
        shared = [p for p, seen in views.items() if set(seen) & set(upper) and set(seen) & set(lower)]
        assert len(shared) >= 4


def test_a_three_face_view_renders_three_faces(quick: VirtualBooth) -> None:
    serial, position = "213622070302", "h01-c1"
    assert quick.sees_three_faces(serial, position)
    labels = render_surfaces(quick, serial, position)
    assert (labels == Material.CUBE).sum() > 1000
    rows, cols = np.nonzero(labels == Material.CUBE)
    assert rows.min() > 0 and cols.min() > 0 and rows.max() < labels.shape[0] - 1 and cols.max() < labels.shape[1] - 1


# --------------------------------------------------------------------------------------------
# Rendering


def _hsv(recording: Recording) -> np.ndarray:
    assert recording.color is not None
    return cv2.cvtColor(recording.color.images[0], cv2.COLOR_RGB2HSV)


def _interior(mask: np.ndarray) -> np.ndarray:
    # two pixels in from the region's edge: no mixed pixels from colour noise or antialiasing
    return cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def test_cube_is_green_and_tripod_is_not(quick: VirtualBooth) -> None:
    serial, position = "213622070102", "h03-c2"
    hsv = _hsv(render_recording(quick, serial, position, np.random.default_rng(SEED)))
    labels = render_surfaces(quick, serial, position, stream="color")
    green = (hsv[..., 0] >= OPENCV_GREEN[0]) & (hsv[..., 0] <= OPENCV_GREEN[1]) & (hsv[..., 1] >= SATURATION_MIN)
    cube, tripod = _interior(labels == Material.CUBE), _interior(labels == Material.TRIPOD)
    assert cube.sum() > 500 and tripod.sum() > 50
    assert green[cube].mean() > 0.85  # the rest are the marker's black lines
    assert green[cube].mean() < 0.99
    assert not green[tripod].any()
    assert not green[_interior(labels == Material.WALL)].any()


def test_colour_and_depth_are_aligned_by_the_recorded_calibration(quick: VirtualBooth) -> None:
    serial, position = "213622070103", "h02-c1"
    camera = quick.camera(serial)
    depth_labels = render_surfaces(quick, serial, position)
    color_labels = render_surfaces(quick, serial, position, stream="color")
    rows, cols = np.nonzero(_interior(depth_labels == Material.CUBE))
    pixels = np.column_stack([cols, rows]).astype(np.float64)
    points_depth = deproject(camera.depth_intrinsics, pixels, render_true_depth_m(quick, serial, position, pixels))
    color_pixels = np.rint(project(camera.color_intrinsics, apply_transform(camera.color_from_depth, points_depth)))
    assert np.mean(color_labels[color_pixels[:, 1].astype(int), color_pixels[:, 0].astype(int)] == Material.CUBE) > 0.99


def test_recording_streams_and_metadata(quick: VirtualBooth) -> None:
    scenario = dataclasses.replace(quick.scenario, frames_per_position=3)
    booth = dataclasses.replace(quick, scenario=scenario)
    recording = render_recording(booth, "213622070204", "h02-c2", np.random.default_rng(SEED))
    assert recording.serial == "213622070204" and recording.depth_scale == 0.001
    assert recording.color is not None and recording.color_intrinsics is not None
    depth, color = recording.depth, recording.color
    assert len(depth.images) == len(color.images) == 3
    assert depth.images[0].dtype == np.uint16 and depth.images[0].shape == (240, 424)
    assert color.images[0].dtype == np.uint8 and color.images[0].shape == (240, 424, 3)
    assert np.allclose(np.diff(depth.timestamps_ms), 1000 / scenario.depth.fps)
    assert np.all(np.diff(depth.frame_numbers) == 1) and depth.timestamp_domain == "hardware_clock"
    assert abs(depth.timestamps_ms[0] - color.timestamps_ms[0]) < 5
    assert not np.array_equal(depth.images[0], depth.images[1])  # noise is drawn per frame
    assert len(recording.frames()) == 3


def test_rendering_is_deterministic(quick: VirtualBooth) -> None:
    first = render_recording(quick, "213622070303", "h04-c1", np.random.default_rng(SEED))
    second = render_recording(quick, "213622070303", "h04-c1", np.random.default_rng(SEED))
    assert first.color is not None and second.color is not None
    assert np.array_equal(first.depth.images[0], second.depth.images[0])
    assert np.array_equal(first.color.images[0], second.color.images[0])
    assert first.depth.timestamps_ms == second.depth.timestamps_ms


def test_depth_faults_are_realistic(standard: VirtualBooth) -> None:
    serial, position = "213622070201", "h02-c3"
    camera = standard.camera(serial)
    depth_m = render_recording(standard, serial, position, np.random.default_rng(SEED)).frames()[0].depth_m
    true_m = render_true_depth_image_m(standard, serial, position)
    height, width = true_m.shape
    band = np.arange(width)[None, :] < camera.depth_intrinsics.fx * STEREO_BASELINE_M / true_m
    assert band[:, :10].all() and np.all(depth_m[band] == 0)
    assert 0.03 <= np.mean(depth_m[~band] == 0) <= 0.05
    # noise: measured against the truth with the camera's own scale bias and smooth error applied
    u, v = np.arange(width) / (width - 1), np.arange(height) / (height - 1)
    expected_m = true_m * camera.depth_scale_bias * (1 + smooth_error_field(camera.smooth_error_coeffs, u, v[:, None]))
    kernel = np.ones((5, 5), np.uint8)
    flat = cv2.dilate(true_m.astype(np.float32), kernel) - cv2.erode(true_m.astype(np.float32), kernel) < FLAT_RANGE_M
    near_1m = flat & (depth_m > 0) & (true_m > 0.8) & (true_m < 1.3)
    assert near_1m.sum() > 5000
    sigma_at_1m = np.std((depth_m - expected_m)[near_1m] / true_m[near_1m] ** 2)
    assert sigma_at_1m == pytest.approx(0.0015, rel=0.15)
    # flying pixels: many pixels at a depth step read a depth between its two sides
    lows, highs = cv2.erode(true_m.astype(np.float32), SMALL), cv2.dilate(true_m.astype(np.float32), SMALL)
    step = (highs - lows > DEPTH_STEP_M) & (depth_m > 0)
    between = step & (depth_m > lows + FLAT_RANGE_M) & (depth_m < highs - FLAT_RANGE_M)
    assert 0.2 < between.sum() / step.sum() < 0.8


def test_depth_scale_bias_and_smooth_error(quick: VirtualBooth) -> None:
    for camera in quick.cameras:
        assert abs(camera.depth_scale_bias - 1) <= quick.scenario.noise.depth_scale_bias_max
        grid = np.stack(np.meshgrid(np.arange(0, 424, 4), np.arange(0, 240, 4)), axis=-1).reshape(-1, 2)
        field = camera.smooth_error(grid)
        assert abs(field.mean()) < 1e-4 and np.sqrt(np.mean(field**2)) == pytest.approx(0.001, rel=0.05)
    assert len({c.depth_scale_bias for c in quick.cameras}) == len(quick.cameras)


# --------------------------------------------------------------------------------------------
# Hard mode


def test_hard_mode_adds_clutter_and_gaps(hard: VirtualBooth) -> None:
    assert any(p.missing_serials for p in hard.positions)
    assert all(not hard.sees_three_faces(s, p.name) for p in hard.positions for s in p.missing_serials)
    assert max(abs(c.depth_scale_bias - 1) for c in hard.cameras) > 0.003
    materials = {p.material for p in hard.static_scene}
    assert {Material.DISTRACTOR, Material.OCCLUDER} <= materials


def test_hard_distractor_is_seen_apart_from_the_cube(hard: VirtualBooth) -> None:
    seen = 0
    for camera in hard.cameras:
        labels = render_surfaces(hard, camera.serial, "h05-c1")
        near_cube = cv2.dilate((labels == Material.CUBE).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        distractor = labels == Material.DISTRACTOR
        seen += distractor.sum() > 200
        assert not (near_cube & distractor).any(), camera.serial
    assert seen >= 4


@pytest.mark.bench
def test_standard_render_time(standard: VirtualBooth) -> None:
    rng = np.random.default_rng(SEED)
    render_recording(standard, "213622070101", "h01-c1", rng)  # warm caches
    start = time.perf_counter()
    for camera in standard.cameras:
        render_recording(standard, camera.serial, "h02-c1", rng)
    per_recording_s = (time.perf_counter() - start) / len(standard.cameras)
    print(f"render_recording at 848x480, 3 frames: {per_recording_s * 1000:.0f} ms")
    assert per_recording_s < 0.25


def test_a_moved_camera_moves_alone_with_its_housing() -> None:
    from calibration.transforms import make_transform  # noqa: PLC0415
    from cameras.virtual_booth.layout import Box, Material  # noqa: PLC0415

    booth = build_booth(load_scenario("quick"), 3)
    serial = booth.rows[1][2]
    knock = make_transform(np.eye(3), [0.01, 0.0, 0.0])

    moved = booth.with_camera_moved(serial, knock)

    np.testing.assert_allclose(moved.camera(serial).world_from_depth, booth.camera(serial).world_from_depth @ knock)
    for camera in booth.cameras:
        if camera.serial != serial:
            np.testing.assert_array_equal(moved.camera(camera.serial).world_from_depth, camera.world_from_depth)
    housings = {p.owner: p for p in moved.static_scene if isinstance(p, Box) and p.material is Material.HOUSING}
    before = {p.owner: p for p in booth.static_scene if isinstance(p, Box) and p.material is Material.HOUSING}
    shift = housings[serial].world_from_box[:3, 3] - before[serial].world_from_box[:3, 3]
    assert np.linalg.norm(shift) == pytest.approx(0.01, abs=1e-9)
    assert [p.name for p in moved.positions] == [p.name for p in booth.positions]


# --------------------------------------------------------------------------------------------
# Depth-error shapes

# SHA-256 of the depth and colour images of a few renders made by the renderer before the
# depth-error shapes and colour effects existed (commit d554358), with numpy 2.4.6 and OpenCV
# 5.1.0: with every new field off, a booth must render bit-identical to it.
RENDERS_BEFORE_SHAPES = {
    "quick": "1c2f8a73649a83c90d77d7b6304be5754db7538177b7efb8a0bb7a403c937f77",
    "hard": "0ae668056de55a9936d03c8b128e6c143c2356a1454eb252d96a9965acbf2988",
}
DIGEST_VERSIONS = ("2.4.6", "5.1.0")
DIGEST_RENDERS = {
    "quick": (("213622070101", "213622070203"), ("h01-c1", "h03-c2")),
    "hard": (("213622070304",), ("h02-c1",)),
}
SHAPE_RMS = 0.001
FIELD_SHAPES = ("tilt_rms", "ripple_rms", "bowl_rms", "pattern_rms")
FINE_UNITS_M = 0.0001  # 0.1 mm depth units: quantisation far below the shapes' errors


def _render_digest(name: str) -> str:
    booth = build_booth(load_scenario(name), SEED)
    digest = hashlib.sha256()
    serials, positions = DIGEST_RENDERS[name]
    for serial in serials:
        for position in positions:
            recording = render_recording(booth, serial, position, np.random.default_rng([SEED, 5]))
            assert recording.color is not None
            for image in (*recording.depth.images, *recording.color.images):
                digest.update(image.tobytes())
    return digest.hexdigest()


@pytest.mark.parametrize("name", sorted(RENDERS_BEFORE_SHAPES))
def test_every_new_field_off_renders_bit_identical_to_before(name: str) -> None:
    if (np.__version__, cv2.__version__) != DIGEST_VERSIONS:
        pytest.skip(f"digests recorded with numpy/OpenCV {DIGEST_VERSIONS}, found {np.__version__}/{cv2.__version__}")
    assert _render_digest(name) == RENDERS_BEFORE_SHAPES[name]


def _faultless(scenario: Scenario, **shapes: float) -> Scenario:
    """The scenario without noise, holes, flying pixels, scale bias or smooth field, in 0.1 mm
    units, with only the given depth-error shapes."""
    noise = dataclasses.replace(
        scenario.noise, depth_sigma_at_1m_m=0.0, hole_fraction=0.0, flying_pixel_fraction=0.0,
        smooth_error_rms=0.0, depth_scale_bias_max=0.0,
    )
    depth = dataclasses.replace(scenario.depth, depth_units_m=FINE_UNITS_M)
    return dataclasses.replace(scenario, noise=noise, depth=depth, depth_error=DepthError(**shapes))


def _image_grid(width: int, height: int) -> np.ndarray:
    return np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1).reshape(-1, 2)


def test_a_flat_wall_with_a_disparity_offset_has_exactly_the_formula_s_error() -> None:
    booth = build_booth(_faultless(load_scenario("quick"), disparity_offset_px=0.1), SEED)
    serial, position = "213622070202", "h02-c1"
    camera = booth.camera(serial)
    d = camera.depth_error.disparity_offset_px
    assert 0.05 <= abs(d) <= 0.1
    depth_m = render_recording(booth, serial, position, np.random.default_rng(SEED)).frames()[0].depth_m
    true_m = render_true_depth_image_m(booth, serial, position)
    wall = _interior(render_surfaces(booth, serial, position) == Material.WALL) & (depth_m > 0)
    assert wall.sum() > 5000
    focal_baseline = camera.depth_intrinsics.fx * 0.055
    expected_m = focal_baseline / (focal_baseline / true_m[wall] + d)
    # half a 0.1 mm depth unit of rounding, float32 depth
    assert np.abs(depth_m[wall] - expected_m).max() < FINE_UNITS_M / 2 + 2e-6
    # the error grows as z^2: at 2 m about four times what it is at 1 m (the wall spans both)
    error_m = depth_m[wall] - true_m[wall]
    assert np.abs(error_m).max() > 1e-3
    np.testing.assert_allclose(error_m, -d * true_m[wall] ** 2 / focal_baseline, rtol=0.02, atol=FINE_UNITS_M)


def test_the_d435_has_its_own_baseline_and_serials() -> None:
    scenario = dataclasses.replace(_faultless(load_scenario("quick"), disparity_offset_px=0.05), camera_model="D435")
    booth = build_booth(scenario, SEED)
    camera = booth.cameras[0]
    assert camera.serial.startswith("72861207") and camera.device.name == "Intel RealSense D435"
    assert camera.stereo_baseline_m == 0.05
    assert camera.depth_error.focal_baseline_px_m == pytest.approx(camera.depth_intrinsics.fx * 0.05)


@pytest.mark.parametrize("shape", FIELD_SHAPES)
def test_each_field_has_the_rms_the_scenario_asks_and_zero_mean(shape: str) -> None:
    booth = build_booth(_faultless(load_scenario("quick"), **{shape: SHAPE_RMS}), SEED)
    grid = _image_grid(424, 240)
    drawn = []
    for camera in booth.cameras:
        error = camera.depth_error_factor(grid) - 1
        assert np.sqrt(np.mean(error**2)) == pytest.approx(SHAPE_RMS, rel=1e-9), camera.serial
        assert abs(error.mean()) < 1e-12
        drawn.append(error)
    # a fresh draw per camera: no two cameras share a field
    assert min(np.abs(a - b).max() for k, a in enumerate(drawn) for b in drawn[k + 1:]) > SHAPE_RMS / 10


def test_the_rendered_depth_carries_exactly_the_ground_truth_s_error_model() -> None:
    shapes = dict(disparity_offset_px=0.08, **dict.fromkeys(FIELD_SHAPES, SHAPE_RMS))
    scenario = _faultless(load_scenario("quick"), **shapes)
    scenario = dataclasses.replace(scenario, noise=dataclasses.replace(scenario.noise, smooth_error_rms=SHAPE_RMS,
                                                                        depth_scale_bias_max=0.003))
    booth = build_booth(scenario, SEED)
    serial, position = "213622070303", "h03-c1"
    camera = booth.camera(serial)
    depth_m = render_recording(booth, serial, position, np.random.default_rng(SEED)).frames()[0].depth_m
    true_m = render_true_depth_image_m(booth, serial, position)
    surface = _interior(render_surfaces(booth, serial, position) >= 0) & (depth_m > 0)
    rows, cols = np.nonzero(surface)
    expected_m = camera.recorded_depth_m(true_m[rows, cols], np.column_stack([cols, rows]))
    assert len(rows) > 20000
    assert np.abs(depth_m[rows, cols] - expected_m).max() < FINE_UNITS_M / 2 + 5e-6
    relative = depth_m[rows, cols] / true_m[rows, cols] - 1
    assert np.std(relative) > 2 * SHAPE_RMS  # five fields and a z^2 disparity error are there


def test_the_fields_have_their_shapes() -> None:
    width, height = 424, 240
    grid = _image_grid(width, height)
    columns, rows = grid[:, 0].astype(np.float64), grid[:, 1].astype(np.float64)
    design_plane = np.column_stack([np.ones(len(grid)), columns, rows])
    for seed in range(3):
        booth = build_booth(_faultless(load_scenario("quick"), tilt_rms=SHAPE_RMS), seed)
        tilt = booth.cameras[0].depth_error_factor(grid) - 1
        plane_residual = tilt - design_plane @ np.linalg.lstsq(design_plane, tilt, rcond=None)[0]
        assert np.abs(plane_residual).max() < 1e-12
        booth = build_booth(_faultless(load_scenario("quick"), bowl_rms=SHAPE_RMS), seed)
        camera = booth.cameras[0]
        bowl = camera.depth_error_factor(grid) - 1
        # quadratic and rotationally symmetric: a + b u + c v + e (u^2 + v^2), centred near the principal point
        design = np.column_stack([design_plane, columns**2 + rows**2])
        a, b, c, e = np.linalg.lstsq(design, bowl, rcond=None)[0]
        assert np.abs(bowl - design @ [a, b, c, e]).max() < 1e-9
        centre = np.array([-b, -c]) / (2 * e)
        intrinsics = camera.depth_intrinsics
        assert np.linalg.norm(centre - [intrinsics.ppx, intrinsics.ppy]) <= 0.25 * width + 1e-6
        booth = build_booth(_faultless(load_scenario("quick"), ripple_rms=SHAPE_RMS), seed)
        ripple = (booth.cameras[0].depth_error_factor(grid) - 1).reshape(height, width)
        spectrum = np.abs(np.fft.fft2(ripple * np.outer(np.hanning(height), np.hanning(width))))
        k_v, k_u = np.unravel_index(np.argmax(spectrum), spectrum.shape)
        cycles_u = min(k_u, width - k_u)  # cycles across the width and the height at the peak
        cycles_v = min(k_v, height - k_v)
        assert 1.5 <= cycles_u + cycles_v <= 5.5  # 2-4 cycles along the ripple (FFT bins of one cycle)


def test_the_fixed_pattern_has_blobs_of_the_asked_size() -> None:
    pattern = fixed_pattern(3, 15.0, 424, 240)
    assert abs(pattern.mean()) < 1e-12 and np.sqrt(np.mean(pattern**2)) == pytest.approx(1.0)
    # autocorrelation along rows: full width at half maximum = 15 px
    spectrum = np.fft.rfft(pattern, n=2 * pattern.shape[1], axis=1)
    correlation = np.fft.irfft(np.abs(spectrum) ** 2, axis=1).mean(axis=0)[:40]
    correlation /= correlation[0]
    half_width_px = np.interp(0.5, correlation[::-1], np.arange(40)[::-1])
    assert 2 * half_width_px == pytest.approx(15.0, rel=0.15)
    assert fixed_pattern(3, 15.0, 424, 240) is pattern and not np.array_equal(fixed_pattern(4, 15.0, 424, 240), pattern)


def test_a_shape_switched_on_leaves_every_other_draw_alone() -> None:
    quick = load_scenario("quick")
    plain = build_booth(quick, SEED)
    tilt = build_booth(dataclasses.replace(quick, depth_error=DepthError(tilt_rms=SHAPE_RMS)), SEED)
    everything = build_booth(dataclasses.replace(quick, depth_error=DepthError(
        disparity_offset_px=0.08, tilt_rms=SHAPE_RMS, ripple_rms=SHAPE_RMS, bowl_rms=SHAPE_RMS, pattern_rms=SHAPE_RMS,
    )), SEED)
    for before, with_tilt, with_all in zip(plain.cameras, tilt.cameras, everything.cameras, strict=True):
        assert np.array_equal(before.world_from_depth, with_all.world_from_depth)
        assert before.smooth_error_coeffs == with_all.smooth_error_coeffs
        assert before.depth_scale_bias == with_all.depth_scale_bias
        assert with_tilt.depth_error.tilt_per_px == with_all.depth_error.tilt_per_px != (0.0, 0.0)
    cube_poses = [[p.world_from_cube.tolist() for p in booth.positions] for booth in (plain, everything)]
    assert cube_poses[0] == cube_poses[1]


def test_ground_truth_describes_each_camera_s_depth_error() -> None:
    scenario = dataclasses.replace(load_scenario("quick"), depth_error=DepthError(disparity_offset_px=0.05,
                                                                                 pattern_rms=SHAPE_RMS))
    booth = build_booth(scenario, SEED)
    truth = json.loads(json.dumps(booth.ground_truth()))
    for camera in booth.cameras:
        described = truth["depth_error"]["cameras"][camera.serial]
        assert described["disparity_offset_px"] == camera.depth_error.disparity_offset_px != 0
        assert described["pattern_seed"] == camera.depth_error.pattern_seed
        assert truth["depth_error"]["stereo_baseline_m"][camera.serial] == 0.055


@pytest.mark.parametrize(("text", "message"), [
    ("[depth_error]\ntilt_rms = -0.001\n", r"field 'depth_error\.tilt_rms': must be >= 0"),
    ("[depth_error]\nripple_cycles = [4.0, 2.0]\n", r"field 'depth_error\.ripple_cycles': must be \(min, max\)"),
    ("[depth_error]\nbowl = 0.001\n", r"field 'depth_error\.bowl': unknown field"),
    ('camera_model = "D455"\n', r"field 'camera_model'"),
])
def test_bad_depth_error_fields_are_named(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, "shapes.toml", 'base = "quick"\n' + text)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


def test_the_shipped_all_shapes_scenario_switches_every_shape_on() -> None:
    scenario = load_scenario("depth_shapes")
    shapes = scenario.depth_error
    assert shapes.disparity_offset_px == 0.08 and scenario.noise.smooth_error_rms == SHAPE_RMS
    assert all(getattr(shapes, name) == SHAPE_RMS for name in FIELD_SHAPES)
    assert dataclasses.replace(scenario, depth_error=DepthError(), name="standard",
                               description=load_scenario("standard").description) == load_scenario("standard")


# --------------------------------------------------------------------------------------------
# Colour effects


def _clean_colour(scenario: Scenario, **effects: object) -> Scenario:
    """The scenario without colour noise or per-camera gains, with only the given colour effects."""
    noise = dataclasses.replace(scenario.noise, color_sigma=0.0, color_gain_max=0.0)
    return dataclasses.replace(scenario, noise=noise, color_effects=ColorEffects(**effects))  # type: ignore[arg-type]


def _colour_and_labels(booth: VirtualBooth, serial: str, position: str) -> tuple[np.ndarray, np.ndarray]:
    recording = render_recording(booth, serial, position, np.random.default_rng(SEED))
    assert recording.color is not None
    return recording.color.images[0].astype(np.float64), render_surfaces(booth, serial, position, stream="color")


def test_srgb_curve() -> None:
    assert float(srgb_encode(np.float64(0.5))) == pytest.approx(0.7354, abs=1e-4)
    assert float(srgb_encode(np.float64(0.0031308))) == pytest.approx(0.04045, abs=1e-5)
    assert float(srgb_encode(np.float64(1.0))) == pytest.approx(1.0)
    levels = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(srgb_decode(srgb_encode(levels)), levels, atol=1e-12)


def test_gamma_encodes_the_linear_image() -> None:
    quick = load_scenario("quick")
    serial, position = "213622070102", "h02-c1"
    linear, labels = _colour_and_labels(build_booth(_clean_colour(quick), SEED), serial, position)
    encoded, _ = _colour_and_labels(build_booth(_clean_colour(quick, srgb_gamma=True), SEED), serial, position)
    lit = linear > 0.05 * 255  # where the curve's slope (at most 2.5 here) keeps rounding small
    expected = 255 * srgb_encode(linear[lit] / 255)
    assert lit.mean() > 0.5
    assert np.abs(encoded[lit] - expected).max() <= 2.0
    assert np.median(encoded[lit] - linear[lit]) > 20  # mid tones come out much brighter
    assert (labels >= 0).all()


def test_white_balance_casts_grey_with_the_planckian_gains() -> None:
    scenario = _clean_colour(load_scenario("quick"), white_balance_mired=40.0, light_cct_k=4000.0)
    booth = build_booth(scenario, SEED)
    mireds = [c.white_balance_mired for c in booth.cameras]
    assert max(abs(m) for m in mireds) <= 40 and len(set(mireds)) == len(mireds) and min(mireds) < 0 < max(mireds)
    for camera in booth.cameras[:3]:
        image, labels = _colour_and_labels(booth, camera.serial, "h01-c1")
        wall = _interior(labels == Material.WALL) & (image.max(axis=-1) < 250)
        ratios = image[wall].sum(axis=0) / image[wall, 1].sum()
        neutral = np.array(ALBEDO_WALL) / ALBEDO_WALL[1]
        np.testing.assert_allclose(ratios, neutral * camera.white_balance_gain, rtol=0.01)
    # a camera that took the light for warmer than it is boosts blue: a cool cast, and the reverse
    warm_guess = white_balance_gain(4000.0, 3500.0)
    cool_guess = white_balance_gain(4000.0, 4500.0)
    assert warm_guess[2] > 1 > warm_guess[0] and cool_guess[0] > 1 > cool_guess[2]
    assert white_balance_gain(5000.0, 5000.0) == (1.0, 1.0, 1.0)
    # the locus runs from red to blue as the temperature rises
    assert planckian_rgb(2700.0)[0] > planckian_rgb(4000.0)[0] > planckian_rgb(6500.0)[0]
    assert planckian_rgb(2700.0)[2] < planckian_rgb(4000.0)[2] < planckian_rgb(6500.0)[2]


ALBEDO_WALL = (0.84, 0.84, 0.82)  # the renderer's wall reflectance (linear)


def test_auto_exposure_meters_the_median_to_its_target() -> None:
    scenario = _clean_colour(load_scenario("quick"), srgb_gamma=True, auto_exposure=True, exposure_target=0.45)
    booth = build_booth(scenario, SEED)
    fixed = build_booth(_clean_colour(load_scenario("quick"), srgb_gamma=True), SEED)
    exposures = []
    for camera in booth.cameras[::3]:
        image, _ = _colour_and_labels(booth, camera.serial, "h03-c1")
        luminance = srgb_decode(image / 255) @ np.array([0.2126, 0.7152, 0.0722])
        assert float(srgb_encode(np.median(luminance))) == pytest.approx(0.45, abs=0.01)
        unexposed, _ = _colour_and_labels(fixed, camera.serial, "h03-c1")
        exposures.append(np.median(srgb_decode(image / 255)) / np.median(srgb_decode(unexposed / 255)))
    assert max(exposures) / min(exposures) > 1.05  # each camera meters its own view


def test_highlights_brighten_only_the_cube_mostly_in_its_shiny_spots() -> None:
    quick = load_scenario("quick")
    matte = build_booth(_clean_colour(quick, srgb_gamma=True), SEED)
    spotted = build_booth(_clean_colour(quick, srgb_gamma=True, specular_strength=4.0), SEED)
    unspotted = build_booth(_clean_colour(quick, srgb_gamma=True, specular_strength=4.0, gloss_spot_fraction=0.0), SEED)
    brightest, washed, brightest_unspotted = [], [], []
    for camera in matte.cameras:
        before, labels = _colour_and_labels(matte, camera.serial, "h01-c1")
        after, _ = _colour_and_labels(spotted, camera.serial, "h01-c1")
        cube = labels == Material.CUBE
        assert np.array_equal(before[~cube], after[~cube])
        gain = (after - before).max(axis=-1)[cube]
        assert (gain >= 0).all()
        brightest.append(gain.max())
        washed.append(np.mean(gain > 30))
        brightest_unspotted.append((_colour_and_labels(unspotted, camera.serial, "h01-c1")[0] - before).max())
    assert max(brightest) > 80
    assert max(brightest_unspotted) < max(brightest) / 3  # the matte paint a tenth as glossy: a faint sheen
    assert max(washed) > 2 * min(washed)  # angle dependent: how much of the cube catches a light varies by view
    gloss = gloss_map(0.25)
    assert gloss.shape == (6, 64, 64) and np.mean(gloss == 1.0) == pytest.approx(0.25, abs=0.01)
    assert set(np.unique(gloss)) == {0.1, 1.0}


def test_the_cube_can_be_another_green() -> None:
    quick = load_scenario("quick")
    serial, position = "213622070102", "h03-c2"
    image, labels = _colour_and_labels(build_booth(_clean_colour(quick, cube_albedo=(0.05, 0.40, 0.30)), SEED),
                                       serial, position)
    hsv = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_RGB2HSV)
    cube = _interior(labels == Material.CUBE)
    hue_deg = 60 * (2 + (0.30 - 0.05) / (0.40 - 0.05))  # the albedo's own hue (G largest): 163 deg
    assert np.median(hsv[cube][:, 0]) == pytest.approx(hue_deg / 2, abs=1)  # OpenCV: half degrees


def test_the_shipped_colour_scenario_switches_every_effect_on() -> None:
    effects = load_scenario("colour_realism").color_effects
    assert effects.srgb_gamma and effects.auto_exposure and effects.white_balance_mired > 0
    assert effects.specular_strength > 0 and effects.any and not ColorEffects().any


@pytest.mark.parametrize(("text", "message"), [
    ("[color_effects]\ncube_albedo = [0.1, 1.2, 0.1]\n", r"field 'color_effects\.cube_albedo': each channel"),
    ("[color_effects]\nexposure_target = 1.5\n", r"field 'color_effects\.exposure_target': must be < 1"),
    ("[color_effects]\ngamma = true\n", r"field 'color_effects\.gamma': unknown field"),
])
def test_bad_colour_fields_are_named(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, "colour.toml", 'base = "quick"\n' + text)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


# --------------------------------------------------------------------------------------------
# Layout and scene variations


def _world_points(booth: VirtualBooth, serial: str, position: str) -> tuple[np.ndarray, np.ndarray]:
    """Every depth pixel's true surface point (N, 3) world metres and its material (N,)."""
    camera = booth.camera(serial)
    depth_m = render_true_depth_image_m(booth, serial, position)
    labels = render_surfaces(booth, serial, position)
    rows, cols = np.nonzero(np.isfinite(depth_m))
    points = deproject(camera.depth_intrinsics, np.column_stack([cols, rows]).astype(np.float64), depth_m[rows, cols])
    return apply_transform(camera.world_from_depth, points), labels[rows, cols]


def test_landscape_cameras_have_image_rows_running_down() -> None:
    booth = build_booth(dataclasses.replace(load_scenario("quick"), orientation="landscape"), SEED)
    tilt = np.sin(np.radians(booth.scenario.perturbation.angle_deg))
    for camera in booth.cameras:
        pose = check_transform(camera.world_from_depth)
        assert pose[2, 1] < -0.5 and abs(pose[2, 0]) < tilt  # rows run down the world, columns stay level


def test_the_partial_view_booth_s_middle_row_sees_three_faces_at_few_positions() -> None:
    booth = build_booth(load_scenario("partial_views"), SEED)
    views = booth.ground_truth()["three_face_views"]
    counts = {c.serial: sum(c.serial in seen for seen in views.values()) for c in booth.cameras}
    positions = len(booth.positions)
    for camera in booth.cameras:
        if camera.row == 2:
            assert 1 <= counts[camera.serial] <= positions / 3, counts
        else:
            assert counts[camera.serial] >= 0.8 * positions, counts
    middle = booth.scenario.row_heights_m[1]
    assert any(abs(height - middle) < 0.01 for height in booth.scenario.cube.heights_m)


def _curtain_booth(**walls: object) -> VirtualBooth:
    return build_booth(dataclasses.replace(load_scenario("quick"), walls=Walls(**walls)), SEED)  # type: ignore[arg-type]


def test_a_curtain_is_folded_cloth_where_the_wall_was() -> None:
    booth = _curtain_booth(curtain_sides=("-y",), curtain_fold_depth_m=0.05, curtain_fold_width_m=0.2)
    (curtain,) = [p for p in booth.static_scene if isinstance(p, Curtain)]
    cloth = []
    for camera in booth.cameras:
        points, materials = _world_points(booth, camera.serial, "h01-c1")
        cloth.append(points[materials == Material.CURTAIN])
    points = np.concatenate(cloth)
    assert len(points) > 20000
    local = apply_transform(invert_transform(curtain.world_from_curtain), points)
    np.testing.assert_allclose(local[:, 0], curtain.offset_m(local[:, 1]), atol=2e-5)  # on the cloth
    assert np.ptp(local[:, 0]) == pytest.approx(0.05, abs=0.002)  # 5 cm folds, peak to peak
    normal = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][2]
    assert abs(normal[1]) > 0.999  # hangs along the -y wall, a few cm in front of it
    flatness_m = np.sqrt(np.mean(((points - points.mean(axis=0)) @ normal) ** 2))
    assert flatness_m == pytest.approx(0.025 / np.sqrt(2), rel=0.15)  # far from a plane: a sine's RMS
    wall_y = -(booth.scenario.booth_size_m[1] / 2 + 0.12)
    assert wall_y + 0.06 - 1e-5 < points[:, 1].min() and points[:, 1].max() < wall_y + 0.06 + 0.05 + 1e-5


def test_an_open_side_shows_the_room_beyond() -> None:
    closed = _curtain_booth()
    opened = _curtain_booth(open_sides=("+x",), open_side_distance_m=3.0)
    wall_x, wall_y = np.asarray(closed.scenario.booth_size_m) / 2 + 0.12
    furniture = far = 0
    for camera in opened.cameras:
        points, materials = _world_points(opened, camera.serial, "h02-c1")
        walls = points[materials == Material.WALL]
        walls = walls[np.abs(walls[:, 1]) < wall_y - 0.01]  # not the side walls, which go on into the room
        assert not np.any(np.abs(walls[:, 0] - wall_x) < 0.01)  # no wall where the +x wall was
        far += int(np.sum(points[:, 0] > wall_x + 0.05))  # the room's floor, walls, ceiling and furniture
        furniture += int(np.sum(materials == Material.FURNITURE))
    assert far > 10000 and furniture > 500
    closed_walls = _world_points(closed, "213622070101", "h02-c1")
    assert np.any(np.abs(closed_walls[0][closed_walls[1] == Material.WALL][:, 0] - wall_x) < 0.01)


def test_a_person_beside_the_cube_hides_it_from_some_cameras() -> None:
    quick = load_scenario("quick")
    plain = build_booth(quick, SEED)
    crowded = build_booth(dataclasses.replace(quick, occlusion=Occlusion(person=True)), SEED)
    hidden_somewhere = 0
    for before, position in zip(plain.positions, crowded.positions, strict=True):
        assert position.person_pose is not None and before.person_pose is None
        x, y, yaw = position.person_pose
        offset = np.array([x, y]) - position.world_from_cube[:2, 3]
        assert 0.5 - 1e-9 <= np.linalg.norm(offset) <= 0.65 + 1e-9 or abs(x) > 0.6 or abs(y) > 0.5  # (walls clip)
        assert np.linalg.norm(offset) > 0.45
        assert np.dot([np.cos(yaw), np.sin(yaw)], -offset) == pytest.approx(np.linalg.norm(offset))  # faces it
        lost = []
        for camera in plain.cameras[::2]:
            cube_before = np.sum(render_surfaces(plain, camera.serial, before.name) == Material.CUBE)
            cube_after = np.sum(render_surfaces(crowded, camera.serial, position.name) == Material.CUBE)
            assert cube_after <= cube_before
            lost.append(cube_before - cube_after)
        hidden_somewhere += max(lost) > 100
    assert hidden_somewhere >= 2
    truth = crowded.ground_truth()["scene"]["person_pose"]
    assert set(truth) == {p.name for p in crowded.positions}


def test_stands_near_the_cube_are_fixed_thin_rods() -> None:
    scenario = dataclasses.replace(load_scenario("quick"), occlusion=Occlusion(rods=2, rod_distance_m=(0.25, 0.4)))
    booth = build_booth(scenario, SEED)
    stands = [p for p in booth.static_scene if isinstance(p, Cylinder) and p.material is Material.OCCLUDER]
    assert len(stands) == 2
    for stand in stands:
        assert 0.25 <= np.linalg.norm(stand.start_m[:2]) <= 0.4 and stand.radius_m == 0.015


def test_the_shipped_scene_scenarios() -> None:
    curtain_open = load_scenario("curtain_open")
    assert curtain_open.walls.curtain_sides == ("-y",) and curtain_open.walls.open_sides == ("+x",)
    other = load_scenario("other_booth")
    assert (other.camera_model, other.orientation, other.occlusion.person) == ("D435", "landscape", True)
    assert other.depth_error == load_scenario("depth_shapes").depth_error and other.color_effects.any


@pytest.mark.parametrize(("text", "message"), [
    ('[walls]\ncurtain_sides = ["-y", "-y"]\n', r"field 'walls\.curtain_sides': names a side twice"),
    ('[walls]\nopen_sides = ["north"]\n', r"field 'walls\.open_sides\[0\]'"),
    ("[occlusion]\nperson_distance_m = [0.2, 0.5]\n", r"field 'occlusion\.person_distance_m': min must be >= 0\.45"),
    ('orientation = "sideways"\n', r"field 'orientation'"),
])
def test_bad_scene_fields_are_named(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, "scene.toml", 'base = "quick"\n' + text)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


# --------------------------------------------------------------------------------------------
# The robustness matrix's rows (bench/test_robustness.py)


@pytest.mark.parametrize("size", ["full", "quick"])
def test_every_robustness_row_is_a_valid_scenario_with_its_shape_alone(tmp_path: Path, size: str) -> None:
    from bench.test_robustness import ROWS, SHAPE_FIELDS, row_scenario  # noqa: PLC0415

    shapes = load_scenario("depth_shapes").depth_error
    for base, shape in ROWS:
        path = tmp_path / f"{base}-{shape}-{size}.json"
        path.write_text(json.dumps(row_scenario(base, shape, size)), encoding="utf-8")
        scenario = load_scenario(path)
        reference = load_scenario(base)
        assert scenario.rows == reference.rows and scenario.row_heights_m == reference.row_heights_m
        assert (scenario.depth.width == 424) is (size == "quick")
        on = {f.name for f in dataclasses.fields(DepthError) if getattr(scenario.depth_error, f.name) != getattr(
            DepthError(), f.name)}
        if shape in SHAPE_FIELDS:
            assert scenario.noise.smooth_error_rms == 0.0
            assert on and on <= set(SHAPE_FIELDS[shape]) and SHAPE_FIELDS[shape][0] in on
            amplitude = SHAPE_FIELDS[shape][0]
            scale = 0.5 if size == "quick" and amplitude == "disparity_offset_px" else 1.0
            assert getattr(scenario.depth_error, amplitude) == pytest.approx(scale * getattr(shapes, amplitude))
        elif shape == "own":
            assert scenario.depth_error == DepthError() and scenario.noise == dataclasses.replace(
                reference.noise, hole_blob_px=scenario.noise.hole_blob_px)
        elif shape in ("all", "as_shipped"):
            assert on >= {"disparity_offset_px", "tilt_rms", "ripple_rms", "bowl_rms", "pattern_rms"}

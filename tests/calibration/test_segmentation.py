"""Cube segmentation: on small seeded ray-cast RGB-D frames with misaligned depth and colour sensors
(rules, geometry, highlights), on the virtual booth's renders with real-camera colour (sRGB gamma,
white balance, exposure, shiny paint) against its pixel-exact labels, and on the real D435 recording."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.camera_model import Distortion, Intrinsics, deproject
from calibration.errors import CalibrationError
from calibration.features import observe_cube
from calibration.observation import RejectedObservation
from calibration.rgbd import RGBDFrame
from calibration.segmentation import (
    SegmentationParams,
    color_mask,
    color_mask_in_depth,
    cube_evidence,
    segment_cube,
    white_balance_gains,
)
from calibration.transforms import invert_transform, make_transform
from cameras.playback import read_recording
from cameras.virtual_booth import Material, build_booth, load_scenario, render_recording, render_surfaces

DEPTH_SCALE = 0.001
GREEN = (40, 170, 70)
RED = (200, 30, 40)
GREY = (120, 120, 120)
WHITE = (250, 250, 248)
WALL_DEPTH_M = 2.0
BASELINE_M = 0.015  # the colour sensor sits 15 mm along +x of the depth sensor
DEPTH = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
# Different resolution, focal length, principal point and a lens: nothing coincides with depth.
COLOR = Intrinsics(424, 240, 330.0, 332.0, 215.0, 118.0, Distortion.BROWN_CONRADY, (0.02, -0.01, 0.0005, -0.0004, 0.0))
COLOR_FROM_DEPTH = make_transform(np.eye(3), [-BASELINE_M, 0.0, 0.0])


@dataclasses.dataclass(frozen=True, slots=True)
class Plate:
    """A fronto-parallel rectangular plate in the depth frame: centre (3,) m, half sizes (x, y) m, RGB."""

    centre: tuple[float, float, float]
    half_m: tuple[float, float]
    color: tuple[int, int, int]


# Plates the size of a cube face seen straight on, as far as the geometric check goes (0.4-1.5 faces).
NEAR = Plate((-0.15, 0.0, 0.8), (0.1, 0.1), GREEN)  # ~75 px wide, 0.64 of a face (partly hidden cube)
FAR = Plate((0.25, 0.0, 1.0), (0.145, 0.145), GREEN)  # ~87 px wide: larger in the image, but further away
SPECK = Plate((0.3, -0.18, 0.6), (0.015, 0.015), GREEN)  # nearest of all, ~15 px wide: below min_blob_px
BAR = Plate((-0.15, 0.0, 0.6), (0.3, 0.01), GREY)  # a grey rod in front of NEAR, cutting it in two


def raycast(intrinsics: Intrinsics, camera_from_depth: np.ndarray, squares: Sequence[Plate]) -> np.ndarray:
    """Index (H, W) of the nearest square hit by each pixel's ray (-1 = wall), rays from the library's lens model."""
    u, v = intrinsics.pixel_grid()
    pixels = np.column_stack([u.ravel(), v.ravel()])
    rays = deproject(intrinsics, pixels, np.ones(len(pixels))) @ invert_transform(camera_from_depth)[:3, :3].T
    origin = invert_transform(camera_from_depth)[:3, 3]  # the camera centre in the depth frame
    depth = np.full(len(rays), np.inf)
    index = np.full(len(rays), -1)
    for k, square in enumerate(squares):
        centre = np.asarray(square.centre)
        t = (centre[2] - origin[2]) / rays[:, 2]
        hit_xy = origin[:2] + t[:, None] * rays[:, :2]
        hit = np.all(np.abs(hit_xy - centre[:2]) <= np.asarray(square.half_m), axis=1) & (t > 0) & (t < depth)
        depth[hit], index[hit] = t[hit], k
    return index.reshape(u.shape)


def make_frame(
    squares: Sequence[Plate], rng: np.random.Generator, color: bool = True, shine: Plate | None = None
) -> RGBDFrame:
    """A depth + colour frame of the squares in front of a grey wall, 1 mm depth noise; ``shine``
    paints a specular highlight (white, depth unchanged) where that rectangle is in the colour image."""
    index = raycast(DEPTH, np.eye(4), squares)
    plate_depths = np.array([s.centre[2] for s in squares] + [WALL_DEPTH_M])
    depth_m = plate_depths[index] + rng.normal(0.0, 0.001, index.shape)
    palette = np.array([s.color for s in squares] + [GREY], dtype=np.uint8)
    color_rgb = palette[raycast(COLOR, COLOR_FROM_DEPTH, squares)]
    if shine is not None:
        color_rgb[raycast(COLOR, COLOR_FROM_DEPTH, [shine]) == 0] = WHITE
    return RGBDFrame(
        serial="cam",
        depth_raw=np.rint(depth_m / DEPTH_SCALE).astype(np.uint16),
        depth_scale=DEPTH_SCALE,
        depth_intrinsics=DEPTH,
        color_rgb=color_rgb if color else None,
        color_intrinsics=COLOR if color else None,
        color_from_depth=COLOR_FROM_DEPTH,
    )


def truth(squares: Sequence[Plate], which: int) -> np.ndarray:
    """Depth pixels (H, W) bool where square ``which`` is what the depth sensor sees."""
    return raycast(DEPTH, np.eye(4), squares) == which


def erode(mask: np.ndarray, radius_px: int) -> np.ndarray:
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero(a & b) / np.count_nonzero(a | b))


def test_picks_nearest_of_two_large_blobs_and_ignores_speck() -> None:
    squares = [NEAR, FAR, SPECK]
    result = segment_cube(make_frame(squares, np.random.default_rng(0)))
    assert result.found and result.reason is None
    assert result.blob_count == 2  # the speck is below min_blob_px
    assert np.all(truth(squares, 0)[result.mask])
    assert result.median_depth_m == pytest.approx(NEAR.centre[2], abs=0.002)
    assert np.count_nonzero(truth(squares, 1)) > np.count_nonzero(truth(squares, 0))  # the far one is larger


def test_much_larger_blob_wins_over_nearer_one() -> None:
    small_near = Plate((-0.15, 0.0, 0.9), (0.085, 0.085), GREEN)  # ~57 px wide: < half the far square's area
    squares = [small_near, FAR]
    result = segment_cube(make_frame(squares, np.random.default_rng(1)))
    assert np.all(truth(squares, 1)[result.mask])
    nearest_first = segment_cube(
        make_frame(squares, np.random.default_rng(1)), SegmentationParams(tie_break_area_fraction=0.1)
    )
    assert np.all(truth(squares, 0)[nearest_first.mask])


def test_pieces_cut_off_by_an_occluder_join_the_cube() -> None:
    squares = [NEAR, BAR, FAR]
    result = segment_cube(make_frame(squares, np.random.default_rng(12)))
    near = truth(squares, 0)
    assert result.parts == 2  # both halves of NEAR; FAR is beyond a cube's reach
    assert np.all(near[result.mask])
    rows = np.flatnonzero(result.mask.any(axis=1))
    bar_rows = np.flatnonzero(truth(squares, 1).any(axis=1))
    assert rows.min() < bar_rows.min() and rows.max() > bar_rows.max()  # above and below the bar
    # Taken one by one, each half is under half FAR's size, and the distractor would win.
    alone = segment_cube(make_frame(squares, np.random.default_rng(12)), SegmentationParams(part_distance_m=0.0))
    assert alone.parts == 1 and np.all(truth(squares, 2)[alone.mask])


def test_border_pixels_are_removed() -> None:
    squares = [NEAR]
    params = SegmentationParams(border_erosion_px=3)
    result = segment_cube(make_frame(squares, np.random.default_rng(2)), params)
    region = truth(squares, 0)
    assert not np.any(result.mask & ~erode(region, 3))  # nothing within 3 px of the silhouette
    # The silhouette's own pixel already went as a depth discontinuity, so 3 + 1 px are gone.
    assert iou(result.mask, erode(region, 4)) > 0.95
    assert result.chosen_area_px > result.area_px


def test_mask_lands_on_depth_pixels_through_color_from_depth() -> None:
    squares = [NEAR]
    frame = make_frame(squares, np.random.default_rng(3))
    green = color_mask(frame.color_rgb, SegmentationParams())
    region = truth(squares, 0)
    plate = (frame.depth_raw > 0) & (frame.depth_m < 1.0)  # the wall hidden behind the plate samples green too
    sampled = color_mask_in_depth(frame, green, plate)
    assert iou(sampled, region) > 0.97  # only silhouette pixels may round the other way
    # Control: pretending the images coincide (resize colour to depth) misses by the baseline parallax.
    naive = cv2.resize(green.astype(np.uint8), (DEPTH.width, DEPTH.height), interpolation=cv2.INTER_NEAREST) > 0
    assert iou(naive, region) < 0.85


def test_screening_pass_changes_nothing() -> None:
    frame = make_frame([NEAR, FAR, SPECK], np.random.default_rng(4))
    exact = segment_cube(frame, SegmentationParams(screen_stride_px=1))
    screened = segment_cube(frame, SegmentationParams(screen_stride_px=4))
    np.testing.assert_array_equal(exact.mask, screened.mask)


def test_depth_range_excludes_near_blob() -> None:
    squares = [NEAR, FAR]
    result = segment_cube(make_frame(squares, np.random.default_rng(5)), SegmentationParams(depth_min_m=1.0))
    assert np.all(truth(squares, 1)[result.mask]) and result.found


def test_background_hidden_from_colour_sensor_is_not_cube() -> None:
    # Wall pixels just beside the plate are hidden behind it from the colour sensor and sample
    # green; the depth discontinuity must keep them out of the region.
    squares = [NEAR]
    result = segment_cube(make_frame(squares, np.random.default_rng(6)), SegmentationParams(border_erosion_px=0))
    assert np.all(truth(squares, 0)[result.mask])


def test_hue_range_wraps_through_zero() -> None:
    red = Plate(NEAR.centre, NEAR.half_m, RED)
    frame = make_frame([red], np.random.default_rng(7))
    assert segment_cube(frame).reason == "no green pixels in the colour image"
    assert segment_cube(frame, SegmentationParams(hue_min=170, hue_max=10)).found


def test_reasons_when_nothing_found() -> None:
    rng = np.random.default_rng(8)
    assert segment_cube(make_frame([NEAR], rng, color=False)).reason == "no colour stream"
    only_speck = segment_cube(make_frame([SPECK], rng))
    assert not only_speck.found and only_speck.reason is not None and "too small" in only_speck.reason
    assert not only_speck.mask.any() and only_speck.mask.shape == (DEPTH.height, DEPTH.width)
    beyond = segment_cube(make_frame([NEAR], rng), SegmentationParams(depth_min_m=2.5))
    assert beyond.reason == "no green pixels at 2.5-3 m depth"


def test_malformed_inputs_raise() -> None:
    frame = make_frame([NEAR], np.random.default_rng(9))
    with pytest.raises(CalibrationError, match="colour image"):
        segment_cube(dataclasses.replace(frame, color_rgb=frame.color_rgb[:, :-1]))
    with pytest.raises(CalibrationError, match="depth range"):
        SegmentationParams(depth_min_m=2.0, depth_max_m=1.0)
    with pytest.raises(CalibrationError, match="hue_max"):
        SegmentationParams(hue_max=200)
    with pytest.raises(CalibrationError, match="min_visible_faces"):
        SegmentationParams(min_visible_faces=1.5)



# --------------------------------------------------------------------------------------------
# Is it the cube? Geometry at its depth.


def test_a_small_green_board_is_not_the_cube() -> None:
    """The real D435 recording's circuit board: green, flat, 16 x 12 cm at 0.55 m."""
    board = Plate((0.0, 0.05, 0.55), (0.08, 0.06), GREEN)
    result = segment_cube(make_frame([board], np.random.default_rng(20)))
    assert not result.found and result.reason is not None
    assert "too small for the 250 mm cube" in result.reason and "0.55 m" in result.reason and "flat" in result.reason
    assert result.evidence is not None and result.evidence.planar and result.evidence.area_faces < 0.4
    # The colour rules alone take it: only the geometry says no.
    assert segment_cube(make_frame([board], np.random.default_rng(20)), SegmentationParams(min_visible_faces=0)).found


def test_a_green_sheet_larger_than_a_face_is_not_the_cube_and_the_cube_beside_it_is() -> None:
    towel = Plate((-0.2, 0.0, 1.0), (0.17, 0.18), GREEN)  # the hard booth's towel, nearer than the cube
    face = Plate((0.25, 0.0, 1.3), (0.125, 0.125), GREEN)  # a cube face seen straight on
    alone = segment_cube(make_frame([towel], np.random.default_rng(21)))
    assert not alone.found and alone.reason is not None and "flat sheet larger than a face" in alone.reason
    both = [towel, face]
    result = segment_cube(make_frame(both, np.random.default_rng(21)))
    assert result.found and np.all(truth(both, 1)[result.mask])
    assert result.evidence is not None and result.evidence.area_faces == pytest.approx(1.0, abs=0.15)
    # Without the check the paper's rule takes the nearer, larger towel.
    unchecked = segment_cube(make_frame(both, np.random.default_rng(21)), SegmentationParams(min_visible_faces=0))
    assert np.all(truth(both, 0)[unchecked.mask])


def test_the_cube_size_comes_from_the_booth() -> None:
    big_face = Plate((0.0, 0.0, 1.5), (0.2, 0.2), GREEN)  # a 400 mm cube's face
    frame = make_frame([big_face], np.random.default_rng(22))
    assert not segment_cube(frame).found
    assert segment_cube(frame, edge_m=0.4).found


def test_cube_evidence_counts_faces_at_any_depth() -> None:
    """Points of one, two and three faces of a 250 mm cube, near and far: never rejected; the same
    cube's single face shrunk to a third, or a flat sheet twice a face: rejected."""
    rng = np.random.default_rng(23)
    edge = 0.25
    for depth in (0.6, 1.5, 2.8):
        for faces in (1, 2, 3):
            points, footprint = _cube_view(rng, edge, depth, faces)
            evidence = cube_evidence(points, footprint, edge, 0.4)
            assert evidence.reason is None, (depth, faces, evidence)
            assert evidence.planar == (faces == 1)
        small, footprint = _cube_view(rng, edge / 2, depth, 1)
        assert "too small" in str(cube_evidence(small, footprint, edge, 0.4).reason)
        sheet, footprint = _cube_view(rng, edge * 1.45, depth, 1)
        assert "flat sheet" in str(cube_evidence(sheet, footprint, edge, 0.4).reason)
        truncated = cube_evidence(small, footprint / 4, edge, 0.4, truncated=True)
        assert truncated.reason is None  # cut by the image border: its size is only a lower bound
    # Flying pixels far behind (2 % of the points, 1.3 m back) do not make the cube larger; a tenth does.
    points, footprint = _cube_view(rng, edge, 1.0, 3)
    for share, passes in ((0.02, True), (0.1, False)):
        strays = points[: int(share * len(points))] + np.array([0.0, 0.0, 1.3])
        evidence = cube_evidence(np.concatenate([points, strays]), footprint, edge, 0.4)
        assert (evidence.reason is None) == passes, evidence
        assert evidence.extent_m[0] < np.sqrt(3) * edge


def _cube_view(rng: np.random.Generator, edge: float, depth: float, faces: int) -> tuple[np.ndarray, float]:
    """Points (N, 3) on ``faces`` faces of a cube ``depth`` m ahead, seen from the origin turned
    so that those faces face the camera, with 3 mm noise; and their apparent area (m^2) as
    pixels of 1 mm at 1 m would give it (footprint of each point's share)."""
    turn = {1: np.eye(3), 2: _rotation_y(45.0), 3: _rotation_y(45.0) @ _rotation_x(-35.26)}[faces]
    centre = np.array([0.0, 0.0, depth + edge / 2])
    points, apparent = [], 0.0
    for axis in range(faces):
        normal = -np.eye(3)[[2, 0, 1][axis]]  # -z, then -x, then -y: faces towards the camera
        tangents = np.array([t for t in np.eye(3) if abs(t @ normal) < 0.5])
        square = rng.uniform(-edge / 2, edge / 2, (2000, 2)) @ tangents + normal * edge / 2
        world = square @ turn.T + centre
        points.append(world + rng.normal(0, 0.003, world.shape))
        apparent += edge**2 * abs((turn @ normal)[2])  # orthographic projection of the face
    return np.concatenate(points), apparent


def _rotation_y(degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rotation_x(degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_a_specular_highlight_is_filled_from_depth() -> None:
    face = Plate((0.0, 0.0, 1.0), (0.125, 0.125), GREEN)
    shine = Plate((0.02, -0.03, 1.0), (0.04, 0.03), WHITE)  # the lamp's reflection on the face
    frame = make_frame([face], np.random.default_rng(24), shine=shine)
    spot = truth([shine], 0) & erode(truth([face], 0), 6)
    filled = segment_cube(frame)
    assert filled.found and filled.highlight_px > 0.8 * np.count_nonzero(spot)
    assert np.mean(filled.mask[erode(spot, 1)]) > 0.95
    holed = segment_cube(frame, SegmentationParams(fill_highlights=False))
    assert not holed.mask[erode(spot, 1)].any()  # the colour rules alone leave a hole
    # A white wall beside the face is bright and grey too, but behind a depth discontinuity.
    assert not filled.mask[~truth([face], 0)].any()


# --------------------------------------------------------------------------------------------
# Real colour: the virtual booth's camera colour effects, against its pixel-exact labels.

QUICK_SIZE = """frames_per_position = 1
[depth]
width = 424
height = 240
[color]
width = 424
height = 240
[noise]
hole_blob_px = 5.0
[cube]
heights_m = [1.47, 0.77]
captures_per_height = 1
"""
HARSH = """[color_effects]
cube_albedo = [0.25, 0.50, 0.28]  # a paler green paint
light_cct_k = 3000.0              # warm lamps, misjudged by up to 80 mired: strong casts
white_balance_mired = 80.0
exposure_target = 0.25            # under-exposed
specular_strength = 10.0          # glossy paint over most of the cube
gloss_spot_fraction = 0.6
"""
VIEW_SEED = 3  # the virtual booth's test seeds are 3, 5, 7 and 11; the accuracy bench's is 1
Views = list[tuple[RGBDFrame, np.ndarray]]


def _render_views(folder: Path, base: str, extra: str = "") -> Views:
    """Every other camera's frame at a high and a low position of a quick-sized ``base`` booth, with
    the cube's true pixels (H, W) bool in the depth image."""
    scenario = folder / f"{base}.toml"
    scenario.write_text(f'base = "{base}"\nname = "{base}_quick"\n{QUICK_SIZE}{extra}')
    booth = build_booth(load_scenario(scenario), VIEW_SEED)
    views = []
    for position in booth.positions:
        for camera in booth.cameras[::2]:
            recording = render_recording(booth, camera.serial, position.name, np.random.default_rng(len(views)))
            cube = render_surfaces(booth, camera.serial, position.name, "depth") == Material.CUBE
            views.append((recording.frames()[0], cube))
    return views


@pytest.fixture(scope="module")
def linear_views(tmp_path_factory: pytest.TempPathFactory) -> Views:
    return _render_views(tmp_path_factory.mktemp("linear"), "standard")


@pytest.fixture(scope="module")
def colour_views(tmp_path_factory: pytest.TempPathFactory) -> Views:
    return _render_views(tmp_path_factory.mktemp("colour"), "colour_realism")


@pytest.fixture(scope="module")
def harsh_views(tmp_path_factory: pytest.TempPathFactory) -> Views:
    return _render_views(tmp_path_factory.mktemp("harsh"), "colour_realism", HARSH)


def _scores(views: Views, params: SegmentationParams | None = None) -> np.ndarray:
    """Per view: recall of the cube's inner pixels with depth (3 px in from its outline, which border
    erosion takes) and precision (mask pixels on or next to the cube). (V, 2)."""
    scores = []
    for frame, cube in views:
        result = segment_cube(frame, params)
        inner = erode(cube, 3) & (frame.depth_raw > 0)
        near = cv2.dilate(cube.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        precision = np.count_nonzero(result.mask & near) / max(result.area_px, 1)
        scores.append((np.count_nonzero(result.mask & inner) / np.count_nonzero(inner), precision))
    return np.array(scores)


# Measured (seed 3, 12 views each): recall at least 0.92 (median 0.95) on the linear render and on
# colour_realism, 0.90 (0.95) under the harsh colour and the transforms; precision >= 0.998. The
# bounds allow 1.5x the worst miss. Search thresholds alone: 0.33 (0.59) harsh, 0.76 (0.80) highlight.
MIN_RECALL = 0.85
MIN_PRECISION = 0.99


def test_real_camera_colour_segments_like_the_linear_render(linear_views: Views, colour_views: Views) -> None:
    linear, colour = _scores(linear_views), _scores(colour_views)
    assert linear[:, 0].min() > MIN_RECALL and colour[:, 0].min() > MIN_RECALL, (linear, colour)
    assert linear[:, 1].min() > MIN_PRECISION and colour[:, 1].min() > MIN_PRECISION
    assert np.median(colour[:, 0]) > np.median(linear[:, 0]) - 0.01


def test_thresholds_adapt_to_a_pale_cube_casts_dim_light_and_gloss(harsh_views: Views) -> None:
    adapted = _scores(harsh_views)
    assert adapted[:, 0].min() > MIN_RECALL and adapted[:, 1].min() > MIN_PRECISION, adapted
    # The search thresholds alone (the cube's colour not learnt, highlights not filled) lose half of it.
    fixed = _scores(harsh_views, SegmentationParams(adapt_colour=False, fill_highlights=False))
    assert np.median(fixed[:, 0]) < 0.7 < np.median(adapted[:, 0]), (fixed, adapted)
    masks = [segment_cube(frame) for frame, _ in harsh_views]
    assert any(m.colour is not None and m.colour.white_balance != (1.0, 1.0, 1.0) for m in masks)
    assert sum(m.highlight_px for m in masks) > 0


def _srgb(levels: np.ndarray) -> np.ndarray:
    linear = levels.astype(np.float64) / 255
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.clip(np.rint(encoded * 255), 0, 255).astype(np.uint8)


def _cast(gains: tuple[float, float, float]) -> Callable[[np.ndarray], np.ndarray]:
    return lambda levels: _srgb(np.clip(levels * np.array(gains), 0, 255))


def _shine(levels: np.ndarray) -> np.ndarray:
    """sRGB with a broad white highlight blended over the middle of the image's green."""
    green = color_mask(levels, SegmentationParams())
    rows, cols = np.nonzero(green)
    yy, xx = np.mgrid[: levels.shape[0], : levels.shape[1]]
    radius = np.sqrt(0.1 * len(rows) / np.pi)
    weight = np.clip(1.6 * np.exp(-2 * ((yy - np.median(rows)) ** 2 + (xx - np.median(cols)) ** 2) / radius**2), 0, 1)
    return _srgb(levels + weight[..., None] * (255.0 - levels))


@pytest.mark.parametrize("transform", [_srgb, _cast((1.6, 1.0, 0.5)), _cast((0.6, 1.0, 1.7)), _shine],
                         ids=["srgb", "tungsten", "daylight", "highlight"])
def test_colour_transforms_the_code_was_not_built_from(linear_views: Views, transform: Callable) -> None:
    """Camera colour made here, not by the renderer: the sRGB curve, uncorrected warm and cool
    light, a broad specular highlight on each cube."""
    views = [(dataclasses.replace(frame, color_rgb=transform(frame.color_rgb)), cube) for frame, cube in linear_views]
    scores = _scores(views)
    assert scores[:, 0].min() > MIN_RECALL and scores[:, 1].min() > MIN_PRECISION, scores


def test_white_balance_comes_from_the_greys() -> None:
    grey = np.full((60, 80, 3), 140, dtype=np.uint8)
    assert white_balance_gains(grey) == (1.0, 1.0, 1.0)
    cast = np.clip(grey * np.array([1.25, 1.0, 0.8]), 0, 255).astype(np.uint8)
    gains = white_balance_gains(cast)
    assert gains[0] == pytest.approx(0.8, abs=0.02) and gains[2] == pytest.approx(1.25, abs=0.03)
    assert white_balance_gains(np.zeros((60, 80, 3), dtype=np.uint8)) == (1.0, 1.0, 1.0)  # nothing exposed


# --------------------------------------------------------------------------------------------
# The real D435 recording: a room with a green circuit board and no cube.


def test_the_real_d435_recording_shows_no_cube(real_d435_bag: Path) -> None:
    frames = read_recording(real_d435_bag).frames()
    result = segment_cube(frames[0])
    assert not result.found and result.reason is not None
    assert result.reason.startswith("no object the size of the 250 mm cube")
    assert "too small" in result.reason and "0.5" in result.reason  # the board, 0.55 m away
    # Feature extraction (median depth over the burst) rejects it at segmentation, saying why.
    observation = observe_cube(frames, "h01-c1")
    assert isinstance(observation, RejectedObservation)
    assert observation.reason.startswith("no object the size of the 250 mm cube"), observation.reason

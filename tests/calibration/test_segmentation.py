"""Cube segmentation on small seeded ray-cast RGB-D frames with misaligned depth and colour sensors."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np
import pytest

from calibration.camera_model import Distortion, Intrinsics, deproject
from calibration.errors import CalibrationError
from calibration.rgbd import RGBDFrame
from calibration.segmentation import SegmentationParams, color_mask, color_mask_in_depth, segment_cube
from calibration.transforms import invert_transform, make_transform

DEPTH_SCALE = 0.001
GREEN = (40, 170, 70)
RED = (200, 30, 40)
GREY = (120, 120, 120)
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


def make_frame(squares: Sequence[Plate], rng: np.random.Generator, color: bool = True) -> RGBDFrame:
    """A depth + colour frame of the squares in front of a grey wall, 1 mm depth noise."""
    index = raycast(DEPTH, np.eye(4), squares)
    plate_depths = np.array([s.centre[2] for s in squares] + [WALL_DEPTH_M])
    depth_m = plate_depths[index] + rng.normal(0.0, 0.001, index.shape)
    palette = np.array([s.color for s in squares] + [GREY], dtype=np.uint8)
    color_rgb = palette[raycast(COLOR, COLOR_FROM_DEPTH, squares)]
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

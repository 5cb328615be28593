"""Cube segmentation (paper, section 3.3): green and within the depth range, in depth-image pixels.

Colour decides *what* is cube, depth decides *where*. The colour mask is sampled at every valid
depth pixel through the recording's own geometry (deproject with the depth intrinsics, move into
the colour sensor with ``color_from_depth``, project with the colour intrinsics), so the two
sensors may differ in resolution, lens and position. Pixels at depth discontinuities are cut out
first: the colour sensor sees the scene from a few centimetres away, so background just beside
the silhouette is hidden behind the cube in the colour image and would sample green. The mask is
closed (the cube's black marker lines must not split it), connected regions are found, and the
paper's rule picks the largest; when several are about as large, the nearest one wins (a second
green object further back in the booth is the usual distractor). The region's outline is eroded:
silhouette pixels mix cube and background depths and misregister by a pixel or two.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera_model import Intrinsics, deproject, depth_image_to_points, project
from calibration.errors import CalibrationError
from calibration.rgbd import RGBDFrame
from calibration.transforms import apply_transform

OPENCV_HUE_MAX = 179  # OpenCV stores 8-bit hue as degrees / 2, 0..179
CHANNEL_MAX = 255  # saturation and value are 0..255 in 8-bit HSV
CONNECTIVITY = 8  # diagonal neighbours join a region: silhouette edges of a tilted cube are diagonal
PART_QUANTILE = 0.99  # share of a region's points that must be within reach for it to join the cube


@dataclass(frozen=True, slots=True)
class SegmentationParams:
    """Thresholds of the cube segmentation.

    Hue is on OpenCV's 8-bit scale (0-179, half degrees); ``hue_min > hue_max`` wraps through 0
    (for a red marker). Saturation and value are 0-255. Among the regions of at least
    ``min_blob_px`` pixels, those with an area of at least ``tie_break_area_fraction`` of the
    largest are candidates and the one with the smallest median depth is the cube.
    """

    hue_min: int = 35  # 70 deg, yellow-green: the cube's shaded faces drift towards yellow
    hue_max: int = 85  # 170 deg, blue-green
    saturation_min: int = 80  # grey walls stay below ~50; noisy dark greys (tripod, housings) reach ~110 ...
    value_min: int = 50  # ... but only below this brightness, where hue and saturation are noise
    depth_min_m: float = 0.3  # D4xx minimum range at 848x480
    depth_max_m: float = 3.0  # beyond the booth's far pillar
    max_slant_deg: float = 85.0  # surfaces seen more obliquely than this count as depth discontinuities
    min_blob_px: int = 300  # a 250 mm cube at 3 m still covers ~1500 depth pixels at 848x480
    close_gaps_px: int = 3  # bridges the cube's 5 mm black marker lines (3-5 px at 0.7-1 m, 848x480)
    border_erosion_px: int = 2  # mixed-depth silhouette pixels plus one pixel of registration error
    tie_break_area_fraction: float = 0.5  # "about as large as the largest" for the nearest-blob rule
    part_distance_m: float = 0.45  # a 250 mm cube's points are all within its 433 mm diagonal of each other
    min_part_px: int = 50  # smallest region worth testing as a piece of the cube cut off by an occluder
    screen_stride_px: int = 4  # coarse colour lookup every 4th depth pixel; 1 = exact everywhere (slow)

    def __post_init__(self) -> None:
        for name in ("hue_min", "hue_max"):
            if not 0 <= getattr(self, name) <= OPENCV_HUE_MAX:
                raise CalibrationError(f"segmentation: {name}={getattr(self, name)} is outside 0..{OPENCV_HUE_MAX}")
        for name in ("saturation_min", "value_min"):
            if not 0 <= getattr(self, name) <= CHANNEL_MAX:
                raise CalibrationError(f"segmentation: {name}={getattr(self, name)} is outside 0..{CHANNEL_MAX}")
        if not 0 <= self.depth_min_m < self.depth_max_m:
            raise CalibrationError(f"segmentation: depth range {self.depth_min_m}..{self.depth_max_m} m is empty")
        if not 0 < self.max_slant_deg < 90:
            raise CalibrationError(f"segmentation: max_slant_deg={self.max_slant_deg} not in (0, 90)")
        if self.min_blob_px < 1 or self.screen_stride_px < 1 or self.min_part_px < 1:
            raise CalibrationError("segmentation: min_blob_px, min_part_px and screen_stride_px must be >= 1")
        if not self.part_distance_m >= 0:
            raise CalibrationError(f"segmentation: part_distance_m={self.part_distance_m} must be >= 0")
        if self.border_erosion_px < 0 or self.close_gaps_px < 0:
            raise CalibrationError("segmentation: border_erosion_px and close_gaps_px must be >= 0")
        if not 0 < self.tie_break_area_fraction <= 1:
            raise CalibrationError(
                f"segmentation: tie_break_area_fraction={self.tie_break_area_fraction} not in (0, 1]"
            )


@dataclass(frozen=True, slots=True, eq=False)
class CubeMask:
    """The cube's pixels in the DEPTH image, with what the segmentation saw.

    ``mask`` (H, W) bool in depth-image pixels, after border erosion; ``blob_count`` regions of at
    least ``min_blob_px``; ``chosen_area_px`` the chosen regions' area before erosion;
    ``median_depth_m`` its median depth (NaN if none); ``reason`` says why nothing was found;
    ``parts`` how many regions (the chosen one and pieces an occluder cut off) make up the mask.
    """

    mask: np.ndarray
    blob_count: int
    chosen_area_px: int
    median_depth_m: float
    reason: str | None = None
    parts: int = 0

    @property
    def found(self) -> bool:
        """Whether a cube region survived segmentation."""
        return self.reason is None

    @property
    def area_px(self) -> int:
        """Pixels in the final (eroded) mask."""
        return int(np.count_nonzero(self.mask))


def color_mask(color_rgb: np.ndarray, params: SegmentationParams) -> np.ndarray:
    """Pixels (h, w) bool of a colour image (h, w, 3) uint8 RGB that pass the HSV thresholds."""
    hsv = cv2.cvtColor(np.ascontiguousarray(color_rgb), cv2.COLOR_RGB2HSV)
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    if params.hue_min <= params.hue_max:
        hue_ok = (hue >= params.hue_min) & (hue <= params.hue_max)
    else:
        hue_ok = (hue >= params.hue_min) | (hue <= params.hue_max)
    return hue_ok & (saturation >= params.saturation_min) & (value >= params.value_min)


def _sample_color(frame: RGBDFrame, depth_m: np.ndarray, color_pixels: np.ndarray, where: np.ndarray) -> np.ndarray:
    """The colour mask sampled at the ``where`` (H, W) depth pixels through the frame's geometry."""
    assert frame.color_intrinsics is not None
    points_depth, pixels = depth_image_to_points(frame.depth_intrinsics, depth_m, where)
    uv = project(frame.color_intrinsics, apply_transform(frame.color_from_depth, points_depth))
    height, width = color_pixels.shape
    inside = np.all(np.isfinite(uv), axis=1)
    inside[inside] &= (uv[inside] > -0.5).all(axis=1) & (uv[inside, 0] < width - 0.5) & (uv[inside, 1] < height - 0.5)
    cols, rows = np.rint(uv[inside]).astype(np.intp).T
    hit = np.zeros(len(uv), dtype=bool)
    hit[inside] = color_pixels[rows, cols]
    result = np.zeros(depth_m.shape, dtype=bool)
    depth_cols, depth_rows = pixels[hit].astype(np.intp).T
    result[depth_rows, depth_cols] = True
    return result


def _square(radius_px: int) -> np.ndarray:
    return np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)


def color_mask_in_depth(
    frame: RGBDFrame, color_pixels: np.ndarray, depth_valid: np.ndarray, screen_stride_px: int = 1
) -> np.ndarray:
    """Sample a colour-image mask (h, w) bool at every ``depth_valid`` (H, W) pixel of the depth image.

    Each depth pixel is lifted to 3D with the depth intrinsics, moved into the colour sensor with
    ``frame.color_from_depth`` and projected with the colour intrinsics; pixels that land outside
    the colour image are False. Returns an (H, W) bool mask in depth pixels.

    Projecting through a distorted colour lens costs ~0.2 us per pixel, so with
    ``screen_stride_px`` > 1 a coarse pass over every ``screen_stride_px``-th pixel first finds
    where the (dilated) colour mask is, and only depth pixels within the stride of a coarse hit
    are sampled exactly. Regions narrower than the stride may be missed; a cube never is.
    """
    assert frame.color_intrinsics is not None
    depth_m = frame.depth_m
    if screen_stride_px <= 1:
        return _sample_color(frame, depth_m, color_pixels, depth_valid)
    stride = screen_stride_px
    coarse = np.zeros_like(depth_valid)
    coarse[::stride, ::stride] = depth_valid[::stride, ::stride]
    # A coarse sample up to one stride beside the mask must still count: dilate by a stride in colour pixels.
    ratio = frame.color_intrinsics.fx / frame.depth_intrinsics.fx
    near_color = cv2.dilate(color_pixels.astype(np.uint8), _square(int(np.ceil(stride * ratio)))).astype(bool)
    hits = _sample_color(frame, depth_m, near_color, coarse)
    around = cv2.dilate(hits.astype(np.uint8), _square(stride)).astype(bool) & depth_valid
    return _sample_color(frame, depth_m, color_pixels, around)


def depth_discontinuities(depth_m: np.ndarray, focal_px: float, max_slant_deg: float) -> np.ndarray:
    """Pixels (H, W) bool of a depth image (H, W) in metres at a depth discontinuity.

    A pixel is at a discontinuity when its 3x3 neighbourhood spans more valid depth than a surface
    slanted ``max_slant_deg`` away from the view would (``2 z tan(slant) / focal_px`` across two
    pixels), so the test is the same at every distance and resolution.

    Cutting the mask there separates the cube from what lies behind it. This matters because the
    colour sensor sees the cube from a few centimetres away: background pixels just beside the
    silhouette are hidden behind the cube in the colour image, sample green, and would otherwise
    join the cube's region as a strip of far-away points.
    """
    depth = depth_m.astype(np.float32)
    valid = depth > 0
    kernel = np.ones((3, 3), np.uint8)
    highest = cv2.dilate(depth, kernel)
    lowest = cv2.erode(np.where(valid, depth, np.float32(np.inf)), kernel)  # holes must not count as near
    max_jump = lowest * (2.0 * np.tan(np.radians(max_slant_deg)) / focal_px)
    return valid & (highest - lowest > max_jump)


def _check_frame(frame: RGBDFrame) -> None:
    depth_shape = (frame.depth_intrinsics.height, frame.depth_intrinsics.width)
    if frame.depth_raw.shape != depth_shape:
        raise CalibrationError(
            f"segmentation: depth image {frame.depth_raw.shape} does not match intrinsics {depth_shape}"
        )
    if frame.color_rgb is not None and frame.color_intrinsics is not None:
        color_shape = (frame.color_intrinsics.height, frame.color_intrinsics.width, 3)
        if frame.color_rgb.shape != color_shape or frame.color_rgb.dtype != np.uint8:
            raise CalibrationError(
                f"segmentation: colour image {frame.color_rgb.shape} {frame.color_rgb.dtype} "
                f"does not match intrinsics {color_shape} uint8"
            )


def _nothing(shape: tuple[int, ...], reason: str, blob_count: int = 0, area_px: int = 0) -> CubeMask:
    return CubeMask(np.zeros(shape, dtype=bool), blob_count, area_px, float("nan"), reason)


def _region_points(
    intrinsics: Intrinsics, depth_m: np.ndarray, labels: np.ndarray, label: int, box: np.ndarray
) -> np.ndarray:
    """3D points (N, 3) of one labelled region with depth, searched only inside its bounding ``box``."""
    left, top, width, height = box[:4]
    rows, cols = np.nonzero(labels[top : top + height, left : left + width] == label)
    rows, cols = rows + top, cols + left
    depth = depth_m[rows, cols]
    keep = depth > 0
    return deproject(intrinsics, np.column_stack([cols[keep], rows[keep]]).astype(np.float64), depth[keep])


def _objects(
    intrinsics: Intrinsics, depth_m: np.ndarray, labels: np.ndarray, stats: np.ndarray, params: SegmentationParams
) -> list[tuple[list[int], np.ndarray]]:
    """Candidate objects: each region of ``min_blob_px`` with the regions within a cube's reach of it.

    An occluder in front of the cube (a rod, an arm) cuts its region in pieces; every piece lies
    within the cube's diagonal of any cube point, while a green object elsewhere in the booth does
    not. Returns (labels, points (N, 3)) per object; ``depth_m`` (H, W) is 0 where unusable.
    """
    areas = stats[:, cv2.CC_STAT_AREA]
    pieces = [label for label in range(1, len(stats)) if areas[label] >= params.min_part_px]
    points = {label: _region_points(intrinsics, depth_m, labels, label, stats[label]) for label in pieces}
    objects = []
    for seed in (label for label in pieces if areas[label] >= params.min_blob_px and len(points[label])):
        anchor = np.median(points[seed], axis=0)
        # The quantile, not the maximum: a few flying pixels must not veto a piece of the cube.
        members = [seed] + [
            label
            for label in pieces
            if label != seed
            and len(points[label])
            and np.quantile(np.linalg.norm(points[label] - anchor, axis=1), PART_QUANTILE) <= params.part_distance_m
        ]
        objects.append((members, np.concatenate([points[label] for label in members])))
    return objects


def _choose_object(objects: list[tuple[list[int], np.ndarray]], params: SegmentationParams) -> list[int]:
    """The nearest object among those about as large as the largest (the paper's tie-break)."""
    sizes = np.array([len(points) for _, points in objects])
    candidates = np.flatnonzero(sizes >= params.tie_break_area_fraction * sizes.max())
    nearest = min(candidates, key=lambda k: float(np.median(objects[k][1][:, 2])))
    return objects[nearest][0]


def _morphology(mask: np.ndarray, operation: int, radius_px: int) -> np.ndarray:
    """An OpenCV morphological operation on a bool mask with a disc of ``radius_px``."""
    if radius_px == 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.morphologyEx(mask.astype(np.uint8), operation, kernel).astype(bool)


def segment_cube(frame: RGBDFrame, params: SegmentationParams | None = None) -> CubeMask:
    """Find the cube's pixels in the depth image of ``frame``.

    Returns a :class:`CubeMask` whose ``mask`` is (H, W) bool in depth-image pixels; when nothing
    qualifies the mask is empty and ``reason`` says why. Raises :class:`CalibrationError` only for
    malformed frames (image shapes that contradict their intrinsics).
    """
    params = params or SegmentationParams()
    _check_frame(frame)
    shape = frame.depth_raw.shape
    if frame.color_rgb is None or frame.color_intrinsics is None:
        return _nothing(shape, "no colour stream")
    green = color_mask(frame.color_rgb, params)
    if not green.any():
        return _nothing(shape, "no green pixels in the colour image")
    depth_m = frame.depth_m
    in_range = (depth_m >= params.depth_min_m) & (depth_m <= params.depth_max_m)
    focal_px = min(frame.depth_intrinsics.fx, frame.depth_intrinsics.fy)
    edges = depth_discontinuities(depth_m, focal_px, params.max_slant_deg)
    usable = in_range & ~edges
    candidate = color_mask_in_depth(frame, green, usable, params.screen_stride_px)
    if not candidate.any():
        return _nothing(shape, f"no green pixels at {params.depth_min_m:g}-{params.depth_max_m:g} m depth")
    # Close first: the marker's black lines and depth holes would otherwise cut the cube into pieces;
    # but never across a depth discontinuity, which is what keeps the background apart.
    closed = _morphology(candidate, cv2.MORPH_CLOSE, params.close_gaps_px) & ~edges
    _, labels, stats, _ = cv2.connectedComponentsWithStats(closed.astype(np.uint8), connectivity=CONNECTIVITY)
    objects = _objects(frame.depth_intrinsics, np.where(usable, depth_m, 0.0), labels, stats, params)
    if not objects:
        largest = int(stats[1:, cv2.CC_STAT_AREA].max(initial=0))
        return _nothing(shape, f"largest green region too small ({largest} < {params.min_blob_px} px)")
    members = _choose_object(objects, params)
    region = np.isin(labels, members)
    area = int(stats[members, cv2.CC_STAT_AREA].sum())
    # Pixels without depth count as region while eroding, so the outline shrinks and holes do not grow.
    chosen = _morphology(region | (depth_m == 0), cv2.MORPH_ERODE, params.border_erosion_px) & region & usable
    if not chosen.any():
        return _nothing(
            shape, f"green region vanished after {params.border_erosion_px} px border erosion", len(objects), area
        )
    return CubeMask(chosen, len(objects), area, float(np.median(depth_m[chosen])), parts=len(members))

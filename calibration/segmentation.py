"""Cube segmentation (paper, section 3.3): green and within the depth range, in depth-image pixels,
and shaped like the cube.

Colour decides *what* may be cube, depth decides *where*, and geometry whether it *is*. The colour
mask is sampled at every valid depth pixel through the recording's own geometry (deproject with
the depth intrinsics, move into the colour sensor with ``color_from_depth``, project with the
colour intrinsics), so the two sensors may differ in resolution, lens and position. Pixels at
depth discontinuities are cut out first: the colour sensor sees the scene from a few centimetres
away, so background just beside the silhouette is hidden behind the cube in the colour image and
would sample green. The mask is closed (the cube's black marker lines must not split it),
connected regions are found, pieces an occluder cut off are joined to the region they belong to,
and every candidate object must look like the cube at its depth (:func:`cube_evidence`): a
250 mm cube shows between one and three faces, so its apparent area lies between a face's and
sqrt(3) faces', one face is a square of the known edge, and nothing of it is further apart than
its diagonal. A green circuit board, a towel or a wall with a green cast fails with a reason an
operator understands. Among the objects that pass, the paper's rule picks the largest; when
several are about as large, the nearest one wins. The region's outline is eroded: silhouette
pixels mix cube and background depths and misregister by a pixel or two.

Colour thresholds adapt to each capture. The configured ones only *search* (a broad green band),
in the colours as recorded and, when the booth's greys show a cast, as balanced on them (a strong
cast can turn the cube cyan; a room that is not grey, a yellow wall, fools the balance, and then
the recorded colours are right). The object found sets its own thresholds: hue around its own
median, saturation and brightness relative to its own, so a camera's gamma, white balance and
exposure move them with the cube. Its darker faces and mildly shiny spots join it ring by ring,
while other colours stay out. Strong highlights lose the hue: by dichromatic reflection a shiny
spot is the paint's colour plus the light's (grey, or the cast's colour), so bright pixels whose
chromaticity lies on the way from the cube's to the light's, inside the cube's convex silhouette
(a cube's image is convex) and connected to it without a depth discontinuity, are filled in from
depth, and a glossy face is not lost.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera_model import Intrinsics, deproject, project
from calibration.errors import CalibrationError
from calibration.observation import CUBE_EDGE_M
from calibration.rgbd import RGBDFrame
from calibration.transforms import apply_transform

OPENCV_HUE_MAX = 179  # OpenCV stores 8-bit hue as degrees / 2, 0..179
CHANNEL_MAX = 255  # saturation and value are 0..255 in 8-bit HSV
CONNECTIVITY = 8  # diagonal neighbours join a region: silhouette edges of a tilted cube are diagonal
PART_QUANTILE = 0.99  # share of a region's points that must be within reach for it to join the cube
# Below this chroma (max - min of R, G, B in 8-bit levels) hue is colour noise (3 levels RMS per
# channel gives a chroma of ~5 on grey, rarely above 10): the tripod, housings, the marker lines.
CHROMA_MIN = 12
# Adapting to the cube found: a face's hue drifts with shading, inter-reflections and noise by a
# few degrees, so the band is the object's median hue +- 3 robust sigmas, at least +-8 (16 deg).
HUE_SIGMAS = 3.0
MAD_TO_SIGMA = 1.4826
HUE_TOLERANCE_MIN = 8
# White light added to the cube's green (a shiny spot) halves its saturation where it is as bright
# as the diffuse light; a face turned from the lamp is down to a third of the brightest face.
SATURATION_FRACTION = 0.5
VALUE_FRACTION = 0.25
# Geometry of the cube at its depth (see cube_evidence).
PLANAR_RATIO = 0.2  # a view whose thinnest spread is below this of its second is flat: one face
PLANAR_MAX_FACES = 1.5  # one face, plus a sliver of a second at grazing view, plus perspective
MAX_APPARENT_FACES = np.sqrt(3.0) * 1.25  # a cube's projection is at most sqrt(3) faces; perspective
MAX_SPAN_DIAGONALS = 1.2  # nothing of a cube is further apart than its diagonal sqrt(3) edge
SPAN_QUANTILES = (0.01, 0.99)  # robust extents: a few flying pixels do not make an object larger
MAX_BEYOND_SHARE = 0.05  # flying pixels and strays of an occluder beyond the cube's reach, at most
BORDER_PX = 2  # a region this near the image border may be cut by it: its size is a lower bound
EVIDENCE_POINTS = 2000  # an object's shape statistics need no more of its points
# White balance from the booth's own greys: the enclosure (walls, floor, ceiling) fills most of every
# image and is neutral, so the median colour of the well-exposed pixels is the capture's cast. A
# camera's auto white balance misjudges a light by up to ~100 mired (channel ratios within 1.6x);
# casts within 4 % are left alone. On a pure power-law encoding a channel gain in the encoded image
# is a channel gain of the linear one, so gains apply to the recorded values directly.
MAX_CAST = 1.6
NEGLIGIBLE_CAST = 0.04
EXPOSED = (0.1 * CHANNEL_MAX, 0.95 * CHANNEL_MAX)  # neither dark nor clipped
BALANCE_STRIDE = 4  # every 4th pixel of every 4th row is plenty for a median
ADAPT_MARGIN = 0.25  # the adapted colour grows the object within its bounding box grown by this of its size
# A highlight is at least a quarter of the way from the cube's chromaticity to the light's, within a
# third of that way to either side (noise, the sRGB curve bending the mix); a light closer than this
# (r, g, b fractions) to the cube's colour leaves nothing to tell.
HIGHLIGHT_MIN_MIX = 0.25
HIGHLIGHT_MAX_ASIDE = 0.35
MIN_CHROMATICITY_SPAN = 0.03


@dataclass(frozen=True, slots=True)
class SegmentationParams:
    """Thresholds of the cube segmentation.

    Hue is on OpenCV's 8-bit scale (0-179, half degrees); ``hue_min > hue_max`` wraps through 0
    (for a red marker). Saturation and value are 0-255. The hue band and the saturation and value
    floors are where the cube is *searched*; with ``adapt_colour`` the object found then sets its
    own band and floors from its colour in this capture (module docstring), so they need not fit
    any one camera's gamma or white balance. Among the regions of at least ``min_blob_px`` pixels
    that look like the cube (``min_visible_faces``: the least apparent area, in cube faces, an
    occluded cube may show; 0 turns the geometric check off), those with an area of at least
    ``tie_break_area_fraction`` of the largest are candidates and the one with the smallest median
    depth is the cube. ``fill_highlights``: fill the cube's specular highlights from depth.
    """

    hue_min: int = 35  # 70 deg, yellow-green: a warm cast or a yellowish paint
    hue_max: int = 85  # 170 deg, blue-green: a cool cast
    # Grey walls stay below ~50 even under the white-balance casts of real cameras (R/G and B/G
    # 0.8-1.2); the cube is 100-120 through an sRGB camera, 180 in the renderer's linear light.
    saturation_min: int = 60
    value_min: int = 50  # below this brightness hue and saturation are mostly noise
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
    adapt_colour: bool = True
    fill_highlights: bool = True
    # An occluder (a rod, an arm) may hide part of the cube; less than 0.4 of a face is too little
    # to fit it anyway, and a green circuit board or a marker cap is smaller still.
    min_visible_faces: float = 0.4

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
        if not 0 <= self.min_visible_faces <= 1:
            raise CalibrationError(f"segmentation: min_visible_faces={self.min_visible_faces} not in [0, 1]")


@dataclass(frozen=True, slots=True)
class CubeColour:
    """The cube's colour in one capture and the thresholds adapted to it: ``hue`` its median and
    ``hue_tolerance`` the band's half-width (OpenCV units, the band may wrap through 0), floors of
    saturation and value (0-255), ``value_median`` its median brightness, ``body_rgb`` its median
    colour and ``light_rgb`` the median colour of the capture's greys (the light as recorded),
    all after the ``white_balance`` gains (R, G, B) the capture's greys called for."""

    hue: float
    hue_tolerance: float
    saturation_min: float
    value_min: float
    value_median: float
    body_rgb: tuple[float, float, float]
    light_rgb: tuple[float, float, float]
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True, slots=True)
class CubeEvidence:
    """What depth says about a candidate object at its depth against the cube (edge ``a``).

    ``depth_m`` its median depth; ``planar`` whether it is flat (one face); ``area_faces`` its
    area in faces (``a^2``): for a flat object its true area, else its apparent one (each pixel's
    footprint at its depth); ``extent_m`` its two largest robust extents; ``truncated`` whether it
    touches the image border (then its size is a lower bound); ``reason`` why it is not the
    cube, or None.
    """

    depth_m: float
    planar: bool
    area_faces: float
    extent_m: tuple[float, float]
    truncated: bool
    reason: str | None


@dataclass(frozen=True, slots=True, eq=False)
class CubeMask:
    """The cube's pixels in the DEPTH image, with what the segmentation saw.

    ``mask`` (H, W) bool in depth-image pixels, after border erosion; ``blob_count`` candidate
    objects (regions of at least ``min_blob_px`` with their pieces); ``chosen_area_px`` the chosen
    regions' area before erosion; ``median_depth_m`` its median depth (NaN if none); ``reason``
    says why nothing was found; ``parts`` how many regions (the chosen one and pieces an occluder
    cut off) make up the mask; ``colour`` the cube's colour as the thresholds adapted to it;
    ``evidence`` the geometric check of the chosen object (or of the nearest rejected one);
    ``highlight_px`` pixels of specular highlights filled in from depth.
    """

    mask: np.ndarray
    blob_count: int
    chosen_area_px: int
    median_depth_m: float
    reason: str | None = None
    parts: int = 0
    colour: CubeColour | None = None
    evidence: CubeEvidence | None = None
    highlight_px: int = 0

    @property
    def found(self) -> bool:
        """Whether a cube region survived segmentation."""
        return self.reason is None

    @property
    def area_px(self) -> int:
        """Pixels in the final (eroded) mask."""
        return int(np.count_nonzero(self.mask))


@dataclass(frozen=True, slots=True, eq=False)
class _Hsv:
    """A colour image (h, w) in OpenCV's 8-bit HSV, with its chroma (max - min of R, G, B), each
    channel contiguous (looked up by flat index)."""

    hue: np.ndarray
    saturation: np.ndarray
    value: np.ndarray
    chroma: np.ndarray
    rgb: np.ndarray  # (h * w, 3), or (N, 3) for values looked up

    @classmethod
    def of(cls, color_rgb: np.ndarray) -> _Hsv:
        color_rgb = np.ascontiguousarray(color_rgb)
        hue, saturation, value = cv2.split(cv2.cvtColor(color_rgb, cv2.COLOR_RGB2HSV))
        # OpenCV's S is 255 (max - min) / max and V is max: their product gives the chroma back.
        chroma = (saturation.astype(np.uint16) * value + CHANNEL_MAX // 2) // CHANNEL_MAX
        return cls(hue, saturation, value, chroma, color_rgb.reshape(-1, 3))

    def at(self, flat_index: np.ndarray) -> _Hsv:
        """The values (N,) at flat pixel indices (N,) of the image."""
        channels = (self.hue, self.saturation, self.value, self.chroma)
        return _Hsv(*(np.take(channel, flat_index) for channel in channels), self.rgb[flat_index])


def grey_colour(color_rgb: np.ndarray) -> np.ndarray:
    """The median colour (3,) RGB of a colour image's (h, w, 3) uint8 well-exposed pixels: in a
    booth, its neutral enclosure as recorded, i.e. the light's colour; mid-grey if none is exposed."""
    sample = color_rgb[::BALANCE_STRIDE, ::BALANCE_STRIDE].reshape(-1, 3)
    brightest = sample.max(axis=1)
    exposed = sample[(brightest > EXPOSED[0]) & (brightest < EXPOSED[1])]
    if not len(exposed):
        return np.full(3, CHANNEL_MAX / 2)
    return np.maximum(np.median(exposed, axis=0), 1.0)


def white_balance_gains(color_rgb: np.ndarray) -> tuple[float, float, float]:
    """Gains (R, G, B), green 1, that make :func:`grey_colour` of a colour image (h, w, 3) uint8
    grey, within ``MAX_CAST``; (1, 1, 1) when the cast is negligible."""
    grey = grey_colour(color_rgb)
    gains = np.clip(grey[1] / grey, 1 / MAX_CAST, MAX_CAST)
    if np.all(np.abs(gains - 1) < NEGLIGIBLE_CAST):
        return (1.0, 1.0, 1.0)
    return (float(gains[0]), 1.0, float(gains[2]))


def _balanced(color_rgb: np.ndarray, gains: tuple[float, float, float]) -> np.ndarray:
    if gains == (1.0, 1.0, 1.0):
        return color_rgb
    return cv2.transform(np.ascontiguousarray(color_rgb), np.diag(gains))  # saturates at 255


def _hue_distance(hue: np.ndarray, centre: float) -> np.ndarray:
    """Circular distance (OpenCV hue units) of hues from ``centre``."""
    difference = np.abs(hue.astype(np.float32) - np.float32(centre))
    return np.minimum(difference, OPENCV_HUE_MAX + 1 - difference)


def _search_mask(hsv: _Hsv, params: SegmentationParams) -> np.ndarray:
    hue = hsv.hue
    if params.hue_min <= params.hue_max:
        hue_ok = (hue >= params.hue_min) & (hue <= params.hue_max)
    else:
        hue_ok = (hue >= params.hue_min) | (hue <= params.hue_max)
    return hue_ok & (hsv.saturation >= params.saturation_min) & (hsv.value >= params.value_min) & (
        hsv.chroma >= CHROMA_MIN)


def color_mask(color_rgb: np.ndarray, params: SegmentationParams) -> np.ndarray:
    """Pixels (h, w) bool of a colour image (h, w, 3) uint8 RGB within the search thresholds
    (hue band, saturation and value floors, and a chroma above colour noise) as recorded or
    white-balanced on its greys (:func:`white_balance_gains`)."""
    return np.logical_or.reduce([look.search for look in _looks(color_rgb, params)])


def _adapted_mask(hsv: _Hsv, colour: CubeColour) -> np.ndarray:
    return (
        (_hue_distance(hsv.hue, colour.hue) <= colour.hue_tolerance)
        & (hsv.saturation >= colour.saturation_min)
        & (hsv.value >= colour.value_min)
        & (hsv.chroma >= CHROMA_MIN)
    )


def _highlight_mask(values: _Hsv, colour: CubeColour) -> np.ndarray:
    """Pixels (N,) that are the cube's colour plus the light's: a specular highlight (or clipped).

    Dichromatic reflection: a shiny spot adds light of the illuminant's colour to the paint's, so
    its chromaticity lies on the way from the cube's towards the light's (grey for a balanced
    camera, warm or cool under a cast), and it is brighter than the cube's body."""
    body = np.asarray(colour.body_rgb) / max(sum(colour.body_rgb), 1.0)
    light = np.asarray(colour.light_rgb) / max(sum(colour.light_rgb), 1.0)
    towards = light - body
    span_sq = float(towards @ towards)
    clipped = values.value == CHANNEL_MAX
    if span_sq < MIN_CHROMATICITY_SPAN**2:
        return clipped  # the light is the cube's colour: nothing tells a highlight apart
    rgb = values.rgb.astype(np.float64)
    offset = rgb / np.maximum(rgb.sum(axis=1, keepdims=True), 1.0) - body
    along = offset @ towards / span_sq
    aside_sq = np.sum((offset - along[:, None] * towards) ** 2, axis=1)
    mixed = (along >= HIGHLIGHT_MIN_MIX) & (aside_sq <= (HIGHLIGHT_MAX_ASIDE**2) * span_sq)
    return (mixed & (values.value >= colour.value_median)) | clipped


FULL = (slice(None), slice(None))


class _ColourMap:
    """Which colour pixel each depth pixel lands on, through the frame's geometry (deproject with
    the depth intrinsics, ``color_from_depth``, project with the colour intrinsics), computed only
    for the depth pixels asked about and kept: ``index`` (H, W) holds the flat colour index, -1
    where a pixel lands outside the colour image, -2 where not yet computed. Masks passed to its
    methods are in the coordinates of ``crop`` (row and column slices of the depth image)."""

    UNKNOWN = -2

    def __init__(self, frame: RGBDFrame, depth_m: np.ndarray) -> None:
        assert frame.color_intrinsics is not None
        self.frame, self.depth_m = frame, depth_m
        self.index = np.full(depth_m.shape, self.UNKNOWN, dtype=np.int64)

    def ensure(self, where: np.ndarray, crop: tuple[slice, slice] = FULL) -> None:
        """Compute the colour pixel of every depth pixel of ``where`` with depth."""
        intrinsics = self.frame.color_intrinsics
        assert intrinsics is not None
        index, depth = self.index[crop], self.depth_m[crop]
        rows, cols = np.nonzero(where & (index == self.UNKNOWN) & (depth > 0))
        if not len(rows):
            return
        top, left = crop[0].start or 0, crop[1].start or 0
        pixels = np.column_stack([cols + left, rows + top]).astype(np.float64)
        points = deproject(self.frame.depth_intrinsics, pixels, depth[rows, cols])
        uv = project(intrinsics, apply_transform(self.frame.color_from_depth, points))
        inside = np.all(np.isfinite(uv), axis=1)
        inside[inside] &= (uv[inside] > -0.5).all(axis=1) & (uv[inside, 0] < intrinsics.width - 0.5) & (
            uv[inside, 1] < intrinsics.height - 0.5)
        flat = np.full(len(uv), -1, dtype=np.int64)
        color_cols, color_rows = np.rint(uv[inside]).astype(np.int64).T
        flat[inside] = color_rows * intrinsics.width + color_cols
        index[rows, cols] = flat

    def sample(
        self, where: np.ndarray, test: Callable[[np.ndarray], np.ndarray], crop: tuple[slice, slice] = FULL
    ) -> np.ndarray:
        """The pixels of ``where`` whose colour pixel passes ``test`` (flat colour indices (N,) ->
        bool (N,)); pixels without depth or outside the colour image do not."""
        self.ensure(where, crop)
        result = np.zeros(where.shape, dtype=bool)
        flat = self.index[crop][where]
        known = flat >= 0
        passed = np.zeros(len(flat), dtype=bool)
        passed[known] = test(flat[known])
        result[where] = passed
        return result

    def sample_mask(self, color_pixels: np.ndarray, where: np.ndarray) -> np.ndarray:
        """A colour-image mask (h, w) bool sampled at the depth pixels ``where`` (H, W)."""
        flat_mask = color_pixels.ravel()
        return self.sample(where, lambda flat: flat_mask[flat])

    def screened(self, color_pixels: np.ndarray, depth_valid: np.ndarray, screen_stride_px: int) -> np.ndarray:
        """:func:`color_mask_in_depth` through this map."""
        if screen_stride_px <= 1:
            return self.sample_mask(color_pixels, depth_valid)
        stride = screen_stride_px
        coarse = np.zeros_like(depth_valid)
        coarse[::stride, ::stride] = depth_valid[::stride, ::stride]
        # A coarse sample up to one stride beside the mask must still count: dilate by a stride in colour pixels.
        assert self.frame.color_intrinsics is not None
        ratio = self.frame.color_intrinsics.fx / self.frame.depth_intrinsics.fx
        near_color = cv2.dilate(color_pixels.astype(np.uint8), _square(int(np.ceil(stride * ratio)))).astype(bool)
        hits = self.sample_mask(near_color, coarse)
        around = cv2.dilate(hits.astype(np.uint8), _square(stride)).astype(bool) & depth_valid
        return self.sample_mask(color_pixels, around)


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
    return _ColourMap(frame, frame.depth_m).screened(color_pixels, depth_valid, screen_stride_px)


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


def cube_evidence(
    points_camera: np.ndarray,
    footprint_m2: float,
    edge_m: float,
    min_visible_faces: float,
    truncated: bool = False,
) -> CubeEvidence:
    """Whether an object's depth points (N, 3) metres, camera frame, could be the cube of edge
    ``edge_m``; ``footprint_m2`` is its apparent area (each pixel's footprint at its depth, the
    sum of ``z^2 / (fx fy)``). A flat object must be one face: its true area at most
    ``PLANAR_MAX_FACES`` faces; any other at most ``MAX_APPARENT_FACES`` apparent and no wider
    than the cube's diagonal; each at least ``min_visible_faces`` unless ``truncated`` by the
    image border. See :class:`CubeEvidence`."""
    points = np.asarray(points_camera, dtype=np.float64)
    points = points[:: max(1, len(points) // EVIDENCE_POINTS)]  # shape statistics need no more
    depth = float(np.median(points[:, 2]))
    # Every point of a cube is within its diagonal of every other, so of the object's median point:
    # a few beyond are flying pixels, more are an object larger than the cube.
    reach = MAX_SPAN_DIAGONALS * np.sqrt(3) * edge_m
    near = np.linalg.norm(points - np.median(points, axis=0), axis=1) <= reach
    beyond = 1.0 - float(np.mean(near))
    if np.count_nonzero(near) >= 3:
        points = points[near]
    centroid = points.mean(axis=0)
    _, spreads, axes = np.linalg.svd(points - centroid, full_matrices=False)
    spans = np.ptp(np.quantile((points - centroid) @ axes.T, SPAN_QUANTILES, axis=0), axis=0)
    planar = bool(spreads[2] < PLANAR_RATIO * spreads[1])
    face = edge_m**2
    if planar:
        # Seen obliquely, a face covers fewer pixels: its true area is the footprint over the cosine.
        cosine = abs(axes[2] @ centroid) / np.linalg.norm(centroid)
        area = footprint_m2 / max(cosine, np.cos(np.radians(85.0))) / face
    else:
        area = footprint_m2 / face
    extent = (float(spans[0]), float(spans[1]))
    size = f"{extent[0] * 100:.0f} x {extent[1] * 100:.0f} cm"
    share = f"{area:.2f} of a cube face" if area < 1 else f"{area:.1f} cube faces"
    what = f"green object at {depth:.2f} m ({'flat, ' if planar else ''}{size}, {share})"
    cube = f"the {edge_m * 1000:.0f} mm cube"
    reason = None
    if beyond > MAX_BEYOND_SHARE:
        reason = (f"green object at {depth:.2f} m reaches further than the diagonal of {cube} "
                  f"({beyond:.0%} of it more than {reach * 100:.0f} cm from its middle)")
    elif area < min_visible_faces and not truncated:
        reason = f"{what} is too small for {cube}"
    elif planar and area > PLANAR_MAX_FACES:
        reason = f"{what} is a flat sheet larger than a face of {cube}"
    elif not planar and (area > MAX_APPARENT_FACES or extent[0] > reach):
        reason = f"{what} is larger than {cube}"
    return CubeEvidence(depth, planar, float(area), extent, truncated, reason)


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


def _nothing(
    shape: tuple[int, ...], reason: str, blob_count: int = 0, area_px: int = 0, evidence: CubeEvidence | None = None
) -> CubeMask:
    return CubeMask(np.zeros(shape, dtype=bool), blob_count, area_px, float("nan"), reason, evidence=evidence)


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


def _within_reach(points: np.ndarray, anchor: np.ndarray, reach_m: float) -> bool:
    # The quantile, not the maximum: a few flying pixels must not veto a piece of the cube.
    return bool(len(points)) and float(np.quantile(np.linalg.norm(points - anchor, axis=1), PART_QUANTILE)) <= reach_m


@dataclass(frozen=True, slots=True, eq=False)
class _Object:
    """A candidate: the labels of its regions, their points (N, 3), its pixel area and apparent area."""

    labels: list[int]
    points: np.ndarray
    area_px: int
    footprint_m2: float
    truncated: bool


def _footprint(intrinsics: Intrinsics, depth_m: np.ndarray, region: np.ndarray, points: np.ndarray) -> float:
    """Apparent area (m^2) of a region: each pixel's footprint at its (usable) depth ``depth_m``,
    at the region's median depth where it has none."""
    depth = depth_m[region]
    known = depth > 0
    fill = float(np.median(points[:, 2])) if len(points) else 0.0
    squares = np.sum(depth[known] ** 2) + np.count_nonzero(~known) * fill**2
    return float(squares / (intrinsics.fx * intrinsics.fy))


def _touches_border(region: np.ndarray) -> bool:
    return bool(region[:BORDER_PX].any() or region[-BORDER_PX:].any() or region[:, :BORDER_PX].any()
                or region[:, -BORDER_PX:].any())


def _objects(
    intrinsics: Intrinsics, depth_m: np.ndarray, labels: np.ndarray, stats: np.ndarray, params: SegmentationParams
) -> list[_Object]:
    """Candidate objects: each region of ``min_blob_px`` with the regions within a cube's reach of it.

    An occluder in front of the cube (a rod, an arm) cuts its region in pieces; every piece lies
    within the cube's diagonal of any cube point, while a green object elsewhere in the booth does
    not. ``depth_m`` (H, W) is 0 where unusable.
    """
    areas = stats[:, cv2.CC_STAT_AREA]
    pieces = [label for label in range(1, len(stats)) if areas[label] >= params.min_part_px]
    points = {label: _region_points(intrinsics, depth_m, labels, label, stats[label]) for label in pieces}
    objects = []
    for seed in (label for label in pieces if areas[label] >= params.min_blob_px and len(points[label])):
        anchor = np.median(points[seed], axis=0)
        members = [seed] + [
            label for label in pieces
            if label != seed and _within_reach(points[label], anchor, params.part_distance_m)
        ]
        cloud = np.concatenate([points[label] for label in members])
        region = np.isin(labels, members)
        footprint = _footprint(intrinsics, depth_m, region, cloud)
        objects.append(_Object(members, cloud, int(areas[members].sum()), footprint, _touches_border(region)))
    return objects


def _choose_object(objects: Sequence[_Object], params: SegmentationParams) -> _Object:
    """The nearest object among those about as large as the largest (the paper's tie-break)."""
    sizes = np.array([len(candidate.points) for candidate in objects])
    candidates = np.flatnonzero(sizes >= params.tie_break_area_fraction * sizes.max())
    return objects[min(candidates, key=lambda k: float(np.median(objects[k].points[:, 2])))]


def _morphology(mask: np.ndarray, operation: int, radius_px: int) -> np.ndarray:
    """An OpenCV morphological operation on a bool mask with a disc of ``radius_px``."""
    if radius_px == 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.morphologyEx(mask.astype(np.uint8), operation, kernel).astype(bool)


def _cube_colour(look: _Look, colours: _ColourMap, region: np.ndarray) -> CubeColour | None:
    """The colour of the object's pixels that passed the search thresholds (marker lines, holes and
    highlights left out), and the thresholds adapted to it (see the constants); None without any."""
    crop = _crop(region, 0.0)
    colours.ensure(region[crop], crop)
    flat = colours.index[crop][region[crop]]
    flat = flat[flat >= 0]
    flat = flat[look.search.ravel()[flat]]
    if not len(flat):
        return None
    own = look.hsv.at(flat)
    hue = own.hue.astype(np.float64)
    # A circular median about the first guess: hue wraps, and a red marker's band does too.
    period = OPENCV_HUE_MAX + 1
    first = float(np.median(hue))
    offsets = (hue - first + period / 2) % period - period / 2
    centre = (first + float(np.median(offsets))) % period
    spread = MAD_TO_SIGMA * float(np.median(np.abs(offsets - np.median(offsets))))
    value = float(np.median(own.value))
    return CubeColour(
        hue=centre,
        hue_tolerance=max(HUE_TOLERANCE_MIN, HUE_SIGMAS * spread),
        saturation_min=SATURATION_FRACTION * float(np.median(own.saturation)),
        value_min=VALUE_FRACTION * value,
        value_median=value,
        body_rgb=tuple(float(c) for c in np.median(own.rgb, axis=0)),  # type: ignore[arg-type]
        light_rgb=tuple(float(c) for c in look.light_rgb),  # type: ignore[arg-type]
        white_balance=look.gains,
    )


@dataclass(frozen=True, slots=True, eq=False)
class _Scene:
    """What segmentation derives from a frame once: depth in metres, what is usable and the edges."""

    frame: RGBDFrame
    depth_m: np.ndarray
    usable: np.ndarray
    usable_depth_m: np.ndarray  # 0 where not usable
    edges: np.ndarray
    params: SegmentationParams

    def regions(self, candidate: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed candidate pixels cut at depth edges, labelled: labels (H, W) and their stats."""
        # Close first: the marker's black lines and depth holes would otherwise cut the cube into
        # pieces; but never across a depth discontinuity, which is what keeps the background apart.
        closed = _morphology(candidate, cv2.MORPH_CLOSE, self.params.close_gaps_px) & ~self.edges
        _, labels, stats, _ = cv2.connectedComponentsWithStats(closed.astype(np.uint8), connectivity=CONNECTIVITY)
        return labels, stats


def _crop(region: np.ndarray, margin: float) -> tuple[slice, slice]:
    """The bounding box of a region grown by ``margin`` of its size on every side, as slices."""
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    grow_rows = int(np.ceil(margin * (rows[-1] - rows[0] + 1)))
    grow_cols = int(np.ceil(margin * (cols[-1] - cols[0] + 1)))
    return (slice(max(rows[0] - grow_rows, 0), rows[-1] + grow_rows + 1),
            slice(max(cols[0] - grow_cols, 0), cols[-1] + grow_cols + 1))


def _connected_to(seed: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` (H, W) bool in its connected regions that contain a pixel of ``seed``."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=CONNECTIVITY)
    touching = np.unique(labels[seed & mask])
    return np.isin(labels, touching[touching > 0])


def _adapt(scene: _Scene, hsv: _Hsv, colours: _ColourMap, colour: CubeColour, region: np.ndarray) -> np.ndarray:
    """The object's region grown with the thresholds adapted to its colour: its darker faces and
    mildly shiny spots that connect to it join it. Region (H, W) bool.

    Grown ring by ring (each as wide as the gaps closing bridges), so only pixels next to the
    object are looked up, and only within its bounding box grown by ``ADAPT_MARGIN``: it is the
    object's colour that was learnt, not the booth's."""
    crop = _crop(region, ADAPT_MARGIN)
    own, usable = region[crop], scene.usable[crop]
    grown, tried = own.copy(), own.copy()
    step = _square(scene.params.close_gaps_px + 1)
    while True:
        ring = cv2.dilate(grown.astype(np.uint8), step).astype(bool) & usable & ~tried
        if not ring.any():
            break
        tried |= ring
        passed = colours.sample(ring, lambda flat: _adapted_mask(hsv.at(flat), colour), crop)
        if not passed.any():
            break
        grown |= passed
    closed = _morphology(grown, cv2.MORPH_CLOSE, scene.params.close_gaps_px) & ~scene.edges[crop]
    result = region.copy()
    result[crop] |= _connected_to(own, closed)
    return result


def _highlights(scene: _Scene, hsv: _Hsv, colours: _ColourMap, colour: CubeColour, region: np.ndarray) -> np.ndarray:
    """Specular highlights on the cube, filled from depth: bright, desaturated pixels inside the
    region's convex hull (a cube's silhouette is convex) that connect to it without crossing a
    depth discontinuity. Returns them (H, W) bool."""
    crop = _crop(region, 0.0)
    own = region[crop]
    rows, cols = np.nonzero(own)
    hull = np.zeros(own.shape, dtype=np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.column_stack([cols, rows]).astype(np.int32)), 1)
    bright = colours.sample(hull.astype(bool) & scene.usable[crop] & ~own,
                            lambda flat: _highlight_mask(hsv.at(flat), colour), crop)
    result = np.zeros(region.shape, dtype=bool)
    if bright.any():
        result[crop] = bright & _connected_to(own, (own | bright) & ~scene.edges[crop])
    return result


def _evidence(scene: _Scene, region: np.ndarray, edge_m: float) -> CubeEvidence:
    crop = _crop(region, 0.0)
    own, depth = region[crop], scene.usable_depth_m[crop]
    rows, cols = np.nonzero(own & (depth > 0))
    pixels = np.column_stack([cols + crop[1].start, rows + crop[0].start]).astype(np.float64)
    points = deproject(scene.frame.depth_intrinsics, pixels, depth[rows, cols])
    footprint = _footprint(scene.frame.depth_intrinsics, depth, own, points)
    return cube_evidence(points, footprint, edge_m, scene.params.min_visible_faces, _touches_border(region))


@dataclass(frozen=True, slots=True, eq=False)
class _Look:
    """The colour image as recorded or white-balanced on its greys (``gains`` R, G, B), in HSV, and
    its pixels (h, w) within the search thresholds."""

    gains: tuple[float, float, float]
    hsv: _Hsv
    search: np.ndarray
    light_rgb: np.ndarray  # (3,) the greys' colour in this look


def _looks(color_rgb: np.ndarray, params: SegmentationParams) -> list[_Look]:
    """The image as recorded and, when its greys show a cast, white-balanced. Both are searched:
    the balance rescues a cube under a strong cast, but a scene that is not grey (a yellow wall)
    fools it, and then the recorded colours are the right ones."""
    raw, grey = _Hsv.of(color_rgb), grey_colour(color_rgb)
    looks = [_Look((1.0, 1.0, 1.0), raw, _search_mask(raw, params), grey)]
    gains = white_balance_gains(color_rgb)
    if gains != (1.0, 1.0, 1.0):
        balanced = _Hsv.of(_balanced(color_rgb, gains))
        looks.append(_Look(gains, balanced, _search_mask(balanced, params), grey * np.array(gains)))
    return looks


def _best_look(looks: Sequence[_Look], colours: _ColourMap, region: np.ndarray) -> _Look:
    """The look in which most of the object's pixels passed the search (the recorded one on a tie)."""
    crop = _crop(region, 0.0)
    colours.ensure(region[crop], crop)
    flat = colours.index[crop][region[crop]]
    flat = flat[flat >= 0]
    return max(looks, key=lambda look: int(np.count_nonzero(look.search.ravel()[flat])))


def _grown(
    scene: _Scene, look: _Look, colours: _ColourMap, region: np.ndarray, evidence: CubeEvidence, edge_m: float
) -> tuple[np.ndarray, CubeColour | None, CubeEvidence, np.ndarray]:
    """The chosen object's region grown with the colour adapted to it and its highlights filled
    (see the module docstring): region, its colour, evidence and the highlight pixels (H, W)."""
    params = scene.params
    colour = _cube_colour(look, colours, region)
    highlights = np.zeros(region.shape, dtype=bool)
    if colour is None:
        return region, None, evidence, highlights
    if params.adapt_colour:
        adapted = _adapt(scene, look.hsv, colours, colour, region)
        adapted_evidence = _evidence(scene, adapted, edge_m)
        # Grown into something that no longer looks like the cube (a green neighbour of its colour
        # in depth contact): the search thresholds' region stands.
        if adapted_evidence.reason is None or params.min_visible_faces == 0:
            region, evidence = adapted, adapted_evidence
    if params.fill_highlights:
        highlights = _highlights(scene, look.hsv, colours, colour, region)
    return region | highlights, colour, evidence, highlights


def segment_cube(frame: RGBDFrame, params: SegmentationParams | None = None, edge_m: float = CUBE_EDGE_M) -> CubeMask:
    """Find the cube (edge ``edge_m``, metres) in the depth image of ``frame``.

    Returns a :class:`CubeMask` whose ``mask`` is (H, W) bool in depth-image pixels; when nothing
    qualifies the mask is empty and ``reason`` says why. Raises :class:`CalibrationError` only for
    malformed frames (image shapes that contradict their intrinsics).
    """
    params = params or SegmentationParams()
    _check_frame(frame)
    shape = frame.depth_raw.shape
    if frame.color_rgb is None or frame.color_intrinsics is None:
        return _nothing(shape, "no colour stream")
    looks = _looks(frame.color_rgb, params)
    green = np.logical_or.reduce([look.search for look in looks])
    if not green.any():
        return _nothing(shape, "no green pixels in the colour image")
    depth_m = frame.depth_m
    in_range = (depth_m >= params.depth_min_m) & (depth_m <= params.depth_max_m)
    edges = depth_discontinuities(depth_m, min(frame.depth_intrinsics.fx, frame.depth_intrinsics.fy),
                                  params.max_slant_deg)
    usable = in_range & ~edges
    scene = _Scene(frame, depth_m, usable, np.where(usable, depth_m, 0.0), edges, params)
    colours = _ColourMap(frame, depth_m)
    candidate = colours.screened(green, usable, params.screen_stride_px)
    if not candidate.any():
        return _nothing(shape, f"no green pixels at {params.depth_min_m:g}-{params.depth_max_m:g} m depth")
    labels, stats = scene.regions(candidate)
    objects = _objects(frame.depth_intrinsics, scene.usable_depth_m, labels, stats, params)
    if not objects:
        largest = int(stats[1:, cv2.CC_STAT_AREA].max(initial=0))
        return _nothing(shape, f"largest green region too small ({largest} < {params.min_blob_px} px)")
    evidence = {id(o): cube_evidence(o.points, o.footprint_m2, edge_m, params.min_visible_faces, o.truncated)
                for o in objects}
    cubes = [o for o in objects if evidence[id(o)].reason is None or params.min_visible_faces == 0]
    if not cubes:
        nearest = min(objects, key=lambda o: evidence[id(o)].depth_m)
        return _nothing(shape, f"no object the size of the {edge_m * 1000:.0f} mm cube: {evidence[id(nearest)].reason}",
                        len(objects), nearest.area_px, evidence[id(nearest)])
    chosen = _choose_object(cubes, params)
    region = np.isin(labels, chosen.labels)
    look = _best_look(looks, colours, region)
    region, colour, found, highlights = _grown(scene, look, colours, region, evidence[id(chosen)], edge_m)
    area = int(np.count_nonzero(region))
    # Pixels without depth count as region while eroding, so the outline shrinks and holes do not grow.
    final = _morphology(region | (depth_m == 0), cv2.MORPH_ERODE, params.border_erosion_px) & region & usable
    if not final.any():
        return _nothing(
            shape, f"green region vanished after {params.border_erosion_px} px border erosion", len(objects), area
        )
    return CubeMask(final, len(objects), area, float(np.median(depth_m[final])), parts=len(chosen.labels),
                    colour=colour, evidence=found, highlight_px=int(np.count_nonzero(highlights)))

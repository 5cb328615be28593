"""Ray casting of the virtual booth and the D4xx sensor faults, vectorised with numpy.

Every camera ray is ``origin + t * direction`` with the direction's camera-frame z equal to 1, so
the ray parameter ``t`` of a hit is its z-depth. Each primitive is intersected analytically
(slab test for boxes, quadratic for cylinders) only over the pixel window its bounding box
projects to, which keeps the small objects (cube, tripod, housings) cheap.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from calibration.camera_model import Distortion, Intrinsics, deproject, project
from calibration.observation import FACE_NORMALS_CUBE
from calibration.transforms import apply_transform, invert_transform
from cameras.errors import CameraError
from cameras.recording import Recording, StreamFrames
from cameras.virtual_booth.layout import (
    GLOSS_GRID,
    MARKER_LINE_HALF_WIDTH_M,
    Box,
    CameraDepthError,
    Curtain,
    Cylinder,
    Material,
    Primitive,
    VirtualBooth,
    VirtualCamera,
    gloss_map,
    highlight_lights,
    marker_lines,
    smooth_error_field,
)
from cameras.virtual_booth.scenario import ColorEffects

FACES_PER_PRIMITIVE = 8  # surface code = primitive index * 8 + face index (boxes have 6 faces)
NO_SURFACE = -1
MIN_HIT_T = 1e-9  # hits this close to the ray origin are the camera's own surface
CULL_MARGIN_PX = 2  # extra pixels around a primitive's projected bounding box
VIEW_CONE_MARGIN_RAD = 0.02  # slack when culling primitives outside a camera's view cone
RAY_GRID_STEP_PX = 8  # spacing of the exactly undistorted rays that colour rays interpolate
DEPTH_MAX_UNITS = np.iinfo(np.uint16).max
# D4xx stereo: the depth origin is the left imager; the right one sits a baseline away along +x,
# so the left-most columns (u < fx * baseline / z) have no match and read zero. (The D415's
# baseline; each camera carries its model's own.)
STEREO_BASELINE_M = 0.055
FLYING_JUMP_M = 0.04  # a 3x3 depth range above this marks a discontinuity (mixed pixels)
SALT_HOLE_SHARE = 0.1  # share of the holes that are isolated pixels rather than blobs
HOLE_QUANTILE_STRIDE = 5  # subsampling of the blob field when finding its hole threshold
FRAME_NUMBER_START_MAX = 10_000
TIMESTAMP_START_RANGE_MS = (1.0e5, 1.0e7)  # hardware clock: time since the device booted
COLOR_CLOCK_OFFSET_MAX_MS = 3.0  # colour and depth sensors expose a few ms apart
COLOR_LEVELS = 255
BYTE_MAX = 255  # the sum of two uniform bytes has mean 255 ...
BYTE_PAIR_STD = float(np.sqrt(2 * (256**2 - 1) / 12))  # ... and this standard deviation
# Lighting: a ceiling lamp on the booth axis, ambient light, and a fill along the view direction
# standing in for inter-reflections (so faces turned away from the lamp are dark, not black).
LAMP_POSITION_M = np.array([0.0, 0.0, 2.35])
AMBIENT = 0.40
LAMP = 0.50
FILL = 0.20
ALBEDO = {  # linear RGB in [0, 1]
    Material.FLOOR: (0.55, 0.54, 0.52),
    Material.WALL: (0.84, 0.84, 0.82),
    Material.CEILING: (0.90, 0.90, 0.90),
    Material.PILLAR: (0.62, 0.63, 0.66),
    Material.HOUSING: (0.12, 0.12, 0.13),
    Material.TRIPOD: (0.22, 0.22, 0.23),
    Material.CUBE: (0.18, 0.62, 0.22),  # HSV hue ~125 deg, saturation ~0.7
    Material.DISTRACTOR: (0.26, 0.60, 0.20),  # a slightly yellower green
    Material.OCCLUDER: (0.05, 0.05, 0.05),  # black cable
    Material.CURTAIN: (0.36, 0.38, 0.45),  # grey-blue cloth
    Material.CLOTHES: (0.10, 0.12, 0.22),  # dark blue
    Material.SKIN: (0.55, 0.38, 0.30),
    Material.FURNITURE: (0.45, 0.33, 0.22),  # wood
}
MARKER_INK = np.array([0.04, 0.04, 0.04])
# Colour effects (scenario.ColorEffects)
SRGB_LINEAR_KNEE = 0.0031308  # sRGB: linear below this, a 1/2.4 power above
SRGB_ENCODED_KNEE = 0.04045
LUMA_WEIGHTS = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)  # Rec. 709 / sRGB luminance
EXPOSURE_STRIDE_PX = 4  # auto exposure meters every 4th pixel
EXPOSURE_GAIN_RANGE = (0.125, 8.0)  # +-3 stops of exposure control
# A ray through the folds' slab is sampled for the cloth, 8 times if it crosses at most 2 half
# folds there (a steep view), 32 times otherwise (grazing), then its bracket is halved 12 times
# (a few micrometres; float32 depth resolves about a micrometre at 2 m).
CURTAIN_STEEP_HALF_WAVES = 2.0
CURTAIN_SAMPLES_STEEP = 8
CURTAIN_SAMPLES_GRAZING = 32
CURTAIN_BISECTIONS = 12
SPECULAR_CUTOFF = 1e-5  # a highlight lobe below this share of its peak is left out (< 0.1 level)
# The face's 2-D coordinates: the two cube axes other than its normal's.
FACE_TANGENT_AXES = ((1, 2), (1, 2), (0, 2), (0, 2), (0, 1), (0, 1))


@dataclass(frozen=True, slots=True, eq=False)
class _Cast:
    """Result of casting rays into a scene: z-depth (..., ) metres, surface code, windows hit."""

    t: np.ndarray
    surface: np.ndarray
    rays_world: np.ndarray  # (3, H, W) float32
    windows: tuple[tuple[int, int, int, int, int], ...]  # (primitive, row0, row1, col0, col1)


# --------------------------------------------------------------------------------------------
# Public API


def render_recording(booth: VirtualBooth, serial: str, position_name: str, rng: np.random.Generator) -> Recording:
    """Render what camera ``serial`` records with the cube at ``position_name``.

    Gives ``frames_per_position`` depth frames (uint16, units of ``depth_units_m``) and colour
    frames (uint8 RGB) with hardware-clock timestamps (ms) at the streams' fps. The geometry is
    cast once; noise, holes and flying pixels are drawn per frame from ``rng``. Cameras in the
    position's ``missing_serials`` render too: leaving their recordings out is the writer's job.
    """
    camera = booth.camera(serial)
    scene = _visible_scene(booth, serial, position_name)
    depth_cast = _cast_image(scene, camera.world_from_depth, camera.depth_intrinsics)
    color_cast = _cast_image(scene, camera.world_from_color, camera.color_intrinsics)
    effects = booth.scenario.color_effects
    linear = _shade(scene, color_cast, camera.world_from_color, effects, booth)
    if effects.any:
        shaded = _camera_response(linear, camera, effects)
    else:  # the renderer's linear image, exactly as before the colour effects existed
        gain = np.asarray(camera.color_gain, dtype=np.float32) * np.float32(COLOR_LEVELS)
        shaded = np.rint(linear * gain).astype(np.int16)
    frames = booth.scenario.frames_per_position
    depth_model = _DepthModel.build(booth, camera, depth_cast.t)
    depth_images = tuple(depth_model.frame(rng) for _ in range(frames))
    noise_table = _noise_table(booth.scenario.noise.color_sigma)
    color_images = tuple(_color_frame(shaded, noise_table, rng) for _ in range(frames))
    start_ms = rng.uniform(*TIMESTAMP_START_RANGE_MS)
    color_start_ms = start_ms + rng.uniform(-COLOR_CLOCK_OFFSET_MAX_MS, COLOR_CLOCK_OFFSET_MAX_MS)
    return Recording(
        device=camera.device,
        depth_scale=booth.scenario.depth.depth_units_m,
        depth_intrinsics=camera.depth_intrinsics,
        depth=_stream(depth_images, booth.scenario.depth.fps, start_ms, rng),
        color_intrinsics=camera.color_intrinsics,
        color=_stream(color_images, booth.scenario.color.fps, color_start_ms, rng),
        color_from_depth=camera.color_from_depth.copy(),
    )


def render_true_depth_m(booth: VirtualBooth, serial: str, position_name: str, pixels: np.ndarray) -> np.ndarray:
    """Noise-free z-depth (N,) in metres at depth-image pixels (N, 2) (column, row; integer =
    pixel centre), without scale bias, smooth error or faults. NaN where a ray hits nothing."""
    camera = booth.camera(serial)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rays_camera = deproject(camera.depth_intrinsics, pixels, np.ones(len(pixels))).T
    rays_world = _rotate(camera.world_from_depth[:3, :3], rays_camera)
    t, _ = _cast_rays(_visible_scene(booth, serial, position_name), camera.world_from_depth[:3, 3], rays_world)
    return np.where(np.isfinite(t), t, np.nan)


def render_true_depth_image_m(booth: VirtualBooth, serial: str, position_name: str) -> np.ndarray:
    """Noise-free z-depth image (H, W) in metres of one camera at one position, as the renderer
    casts it (float32 rays: about 1e-7 relative; use ``render_true_depth_m`` for exact values)."""
    camera = booth.camera(serial)
    cast = _cast_image(_visible_scene(booth, serial, position_name), camera.world_from_depth, camera.depth_intrinsics)
    return np.where(np.isfinite(cast.t), cast.t, np.nan).astype(np.float64)


def render_surfaces(booth: VirtualBooth, serial: str, position_name: str, stream: str = "depth") -> np.ndarray:
    """Material (H, W) int of each pixel of the ``"depth"`` or ``"color"`` image (``Material``
    values, -1 where nothing is hit): pixel-exact labels for tests and segmentation checks."""
    camera = booth.camera(serial)
    if stream not in ("depth", "color"):
        raise CameraError(f"render_surfaces: stream must be 'depth' or 'color', got {stream!r}")
    pose, intrinsics = (
        (camera.world_from_depth, camera.depth_intrinsics)
        if stream == "depth"
        else (camera.world_from_color, camera.color_intrinsics)
    )
    scene = _visible_scene(booth, serial, position_name)
    cast = _cast_image(scene, pose, intrinsics)
    table = np.array([_face_material(p, f) for p in scene for f in range(FACES_PER_PRIMITIVE)] + [NO_SURFACE])
    return table[cast.surface]


# --------------------------------------------------------------------------------------------
# Ray casting


def _visible_scene(booth: VirtualBooth, serial: str, position_name: str) -> tuple[Primitive, ...]:
    # a camera sits inside its own housing: leave it out rather than hit it from within
    return tuple(p for p in booth.scene(position_name) if not (isinstance(p, Box) and p.owner == serial))


def _grid_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame rays (3, H, W) float32 through every pixel centre, z = 1.

    Without distortion the rays are exact. With distortion, librealsense's iterative
    undistortion runs on a coarse grid and is interpolated (bilinear) in between: the field is
    so smooth that the rays reproject within ~1e-3 px, at a tenth of the cost.
    """
    height, width = intrinsics.height, intrinsics.width
    if intrinsics.model is Distortion.NONE or not any(intrinsics.coeffs):
        x = ((np.arange(width) - intrinsics.ppx) / intrinsics.fx).astype(np.float32)
        y = ((np.arange(height) - intrinsics.ppy) / intrinsics.fy).astype(np.float32)
        return np.stack(
            [
                np.broadcast_to(x, (height, width)),
                np.broadcast_to(y[:, None], (height, width)),
                np.ones((height, width), dtype=np.float32),
            ]
        )
    columns = np.unique(np.append(np.arange(0, width, RAY_GRID_STEP_PX), width - 1))
    rows = np.unique(np.append(np.arange(0, height, RAY_GRID_STEP_PX), height - 1))
    grid_columns, grid_rows = np.meshgrid(columns, rows)
    pixels = np.column_stack([grid_columns.ravel(), grid_rows.ravel()]).astype(np.float64)
    coarse = deproject(intrinsics, pixels, np.ones(len(pixels))).reshape(len(rows), len(columns), 3)
    lower_row, row_fraction = _linear_knots(rows, height)
    lower_column, column_fraction = _linear_knots(columns, width)
    fine = []
    for k in range(2):
        # along rows first on the small grid, then along columns at full size
        below, above = coarse[lower_row, :, k], coarse[lower_row + 1, :, k]
        by_row = below + (above - below) * row_fraction[:, None]
        left, right = by_row[:, lower_column], by_row[:, lower_column + 1]
        fine.append((left + (right - left) * column_fraction).astype(np.float32))
    return np.stack([*fine, np.ones((height, width), dtype=np.float32)])


def _linear_knots(knots: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """For each of 0..size-1: the knot index below it and its fraction of the way to the next."""
    positions = np.arange(size)
    lower = np.clip(np.searchsorted(knots, positions, side="right") - 1, 0, len(knots) - 2)
    return lower, (positions - knots[lower]) / (knots[lower + 1] - knots[lower])


@lru_cache(maxsize=64)
def _distortion_margin_px(intrinsics: Intrinsics) -> float:
    # how far (pixels) distortion moves any image point from where the pinhole model puts it
    rays = _grid_rays(intrinsics)[:, ::RAY_GRID_STEP_PX, ::RAY_GRID_STEP_PX].reshape(3, -1).T.astype(np.float64)
    pinhole = rays[:, :2] * [intrinsics.fx, intrinsics.fy] + [intrinsics.ppx, intrinsics.ppy]
    return float(np.abs(project(intrinsics, rays) - pinhole).max())


def _rotate(rotation: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Rays (3, ...) rotated by a 3x3 ``rotation``, keeping the rays' dtype (no copy for identity)."""
    if np.array_equal(rotation, np.eye(3)):
        return rays
    return np.einsum("ij,j...->i...", rotation.astype(rays.dtype), rays)


def _cast_image(scene: tuple[Primitive, ...], world_from_camera: np.ndarray, intrinsics: Intrinsics) -> _Cast:
    """Cast every pixel's ray (float32) into the scene, each primitive only over its window."""
    rays_world = _rotate(world_from_camera[:3, :3], _grid_rays(intrinsics))
    origin = world_from_camera[:3, 3]
    camera_from_world = invert_transform(world_from_camera)
    shape = (intrinsics.height, intrinsics.width)
    t = np.full(shape, np.inf, dtype=np.float32)
    surface = np.full(shape, NO_SURFACE, dtype=np.int32)
    margin = CULL_MARGIN_PX + _distortion_margin_px(intrinsics)
    windows = []
    for index, primitive in enumerate(scene):
        window = _pixel_window(primitive, camera_from_world, intrinsics, margin)
        if window is None:
            continue
        r0, r1, c0, c1 = window
        hit_t, face = _intersect(primitive, origin, rays_world[:, r0:r1, c0:c1])
        t_window, surface_window = t[r0:r1, c0:c1], surface[r0:r1, c0:c1]
        nearer = hit_t < t_window
        t_window[nearer] = hit_t[nearer]
        surface_window[nearer] = index * FACES_PER_PRIMITIVE + face[nearer]
        windows.append((index, r0, r1, c0, c1))
    return _Cast(t=t, surface=surface, rays_world=rays_world, windows=tuple(windows))


def _cast_rays(
    scene: tuple[Primitive, ...], origin: np.ndarray, rays_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays (3, N) (float64 for exact truth) into every primitive: z-depth (N,), surface (N,)."""
    t = np.full(rays_world.shape[1:], np.inf, dtype=rays_world.dtype)
    surface = np.full(rays_world.shape[1:], NO_SURFACE, dtype=np.int32)
    for index, primitive in enumerate(scene):
        hit_t, face = _intersect(primitive, origin, rays_world)
        nearer = hit_t < t
        t[nearer] = hit_t[nearer]
        surface[nearer] = index * FACES_PER_PRIMITIVE + face[nearer]
    return t, surface


def _pixel_window(
    primitive: Primitive, camera_from_world: np.ndarray, intrinsics: Intrinsics, margin_px: float
) -> tuple[int, int, int, int] | None:
    """Pixel rows/columns [r0, r1) x [c0, c1) that can see the primitive; None when none can."""
    full = (0, intrinsics.height, 0, intrinsics.width)
    if isinstance(primitive, Box) and primitive.inside:
        return full
    corners = apply_transform(camera_from_world, primitive.corners_world())
    if np.all(corners[:, 2] <= 0) or _outside_view_cone(corners, intrinsics):
        return None
    if np.any(corners[:, 2] <= MIN_HIT_T):
        return full  # straddles the camera plane: the corners' projections bound nothing
    # the projection of a convex solid in front of the camera lies within its corners' projections
    u = corners[:, 0] / corners[:, 2] * intrinsics.fx + intrinsics.ppx
    v = corners[:, 1] / corners[:, 2] * intrinsics.fy + intrinsics.ppy
    c0 = max(int(np.floor(u.min() - margin_px)), 0)
    c1 = min(int(np.ceil(u.max() + margin_px)) + 1, intrinsics.width)
    r0 = max(int(np.floor(v.min() - margin_px)), 0)
    r1 = min(int(np.ceil(v.max() + margin_px)) + 1, intrinsics.height)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _outside_view_cone(corners_camera: np.ndarray, intrinsics: Intrinsics) -> bool:
    """True when the sphere around the corners (8, 3) lies wholly outside the camera's view cone."""
    centre = corners_camera.mean(axis=0)
    radius = np.linalg.norm(corners_camera - centre, axis=1).max()
    distance = np.linalg.norm(centre)
    if distance <= radius:
        return False
    off_axis = np.arccos(np.clip(centre[2] / distance, -1.0, 1.0))
    return bool(off_axis - np.arcsin(radius / distance) > _view_cone_half_angle(intrinsics))


@lru_cache(maxsize=64)
def _view_cone_half_angle(intrinsics: Intrinsics) -> float:
    # the widest pixel ray's angle from the optical axis, plus a margin for distortion
    rays = _grid_rays(intrinsics)[:, [0, 0, -1, -1], [0, -1, 0, -1]].astype(np.float64)
    return float(np.arctan(np.sqrt(rays[0] ** 2 + rays[1] ** 2).max())) + VIEW_CONE_MARGIN_RAD


def _intersect(primitive: Primitive, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit ``t`` (...) (inf for a miss) and face index (...) of rays (3, ...) from ``origin``."""
    if isinstance(primitive, Box):
        return _intersect_box(primitive, origin, rays)
    t = _intersect_cylinder(primitive, origin, rays) if isinstance(primitive, Cylinder) else _intersect_curtain(
        primitive, origin, rays
    )
    return t, np.zeros(t.shape, dtype=np.int32)


def _intersect_box(box: Box, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test in the box's frame; a ray from inside an ``inside`` box hits where it leaves."""
    rotation = box.world_from_box[:3, :3]
    origin_box = rotation.T @ (origin - box.world_from_box[:3, 3])
    rays_box = _rotate(rotation.T, rays)
    dtype = rays.dtype.type
    near, far = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            # min/max of the two slab distances is right for either sign of the ray, even +-0
            inverse = dtype(1) / rays_box[k]
            t_low = dtype(-box.half_extents_m[k] - origin_box[k]) * inverse
            t_high = dtype(box.half_extents_m[k] - origin_box[k]) * inverse
            far.append(np.maximum(t_low, t_high))
            if not box.inside:
                near.append(np.minimum(t_low, t_high))
    t_exit = np.minimum(np.minimum(far[0], far[1]), far[2])
    if box.inside:
        t, side = t_exit, far
        hit = t_exit > MIN_HIT_T
    else:
        t_enter = np.maximum(np.maximum(near[0], near[1]), near[2])
        t, side = t_enter, near
        hit = (t_enter <= t_exit) & (t_enter > MIN_HIT_T)
    # a ray moving along +axis enters through the -axis face (index 2k+1) and leaves through +axis (2k)
    codes = [np.int8(2 * k) + ((rays_box[k] > 0) != box.inside) for k in range(3)]
    face = np.where(side[0] == t, codes[0], np.where(side[1] == t, codes[1], codes[2]))
    return np.where(hit, t, dtype(np.inf)), face.astype(np.int32)


def _intersect_cylinder(cylinder: Cylinder, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Near-side hit of the cylinder's mantle (the cameras are all outside every cylinder)."""
    dtype = rays.dtype.type
    length = float(np.linalg.norm(cylinder.end_m - cylinder.start_m))
    axis = (cylinder.end_m - cylinder.start_m) / length
    offset = origin - cylinder.start_m
    offset_along = float(offset @ axis)
    offset_across = offset - offset_along * axis
    rays_along = sum(dtype(axis[k]) * rays[k] for k in range(3))
    a = rays[0] ** 2 + rays[1] ** 2 + rays[2] ** 2 - rays_along**2
    half_b = sum(dtype(offset_across[k]) * rays[k] for k in range(3))
    c = dtype(offset_across @ offset_across - cylinder.radius_m**2)
    discriminant = half_b**2 - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-half_b - np.sqrt(np.maximum(discriminant, dtype(0)))) / a
    along = dtype(offset_along) + t * rays_along
    hit = (discriminant >= 0) & (a > 0) & (t > MIN_HIT_T) & (along >= 0) & (along <= length)
    return np.where(hit, t, dtype(np.inf))


def _intersect_curtain(curtain: Curtain, origin: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """First hit of rays (3, ...) from ``origin`` (inside the booth, in front of the cloth) with
    the folded cloth: each ray crosses the slab the folds fill; it is sampled there for the first
    sign change of its signed distance to the cloth (more samples where it crosses many folds,
    at grazing views), and that bracket bisected."""
    dtype = rays.dtype.type
    rotation = curtain.world_from_curtain[:3, :3]
    o = (rotation.T @ (origin - curtain.world_from_curtain[:3, 3])).astype(rays.dtype)
    d = _rotate(rotation.T, rays).reshape(3, -1)
    amplitude = dtype(curtain.fold_amplitude_m)
    wavenumber, phase = dtype(2 * np.pi / curtain.fold_width_m), dtype(curtain.phase_rad)
    result = np.full(d.shape[1], np.inf, dtype=rays.dtype)
    towards = np.flatnonzero(d[0] < 0)  # the camera is on the booth's side: only these can hit
    d = d[:, towards]
    t_enter = np.maximum((amplitude - o[0]) / d[0], dtype(MIN_HIT_T))
    t_exit = np.maximum((-amplitude - o[0]) / d[0], dtype(MIN_HIT_T))
    half_waves = wavenumber * np.abs(d[1]) * (t_exit - t_enter) / dtype(np.pi)
    for rays_of, samples in ((half_waves <= CURTAIN_STEEP_HALF_WAVES, CURTAIN_SAMPLES_STEEP),
                             (half_waves > CURTAIN_STEEP_HALF_WAVES, CURTAIN_SAMPLES_GRAZING)):
        chosen = np.flatnonzero(rays_of)
        if len(chosen) == 0:
            continue
        dx, dy, dz = d[0, chosen], d[1, chosen], d[2, chosen]

        def signed(t: np.ndarray, dx: np.ndarray = dx, dy: np.ndarray = dy) -> np.ndarray:
            return o[0] + t * dx - amplitude * np.sin(wavenumber * (o[1] + t * dy) + phase)  # > 0: booth side

        enter, span = t_enter[chosen], t_exit[chosen] - t_enter[chosen]
        low, high = enter.copy(), np.full_like(enter, np.inf)
        for k in range(1, samples + 1):
            t = enter + span * dtype(k / samples)
            crossed = np.isinf(high) & (signed(t) <= 0)
            high[crossed] = t[crossed]
            low[crossed] = (enter + span * dtype((k - 1) / samples))[crossed]
        found = np.isfinite(high)
        high = np.where(found, high, low)
        for _ in range(CURTAIN_BISECTIONS):
            middle = (low + high) / dtype(2)
            outside = signed(middle) > 0
            low = np.where(outside, middle, low)
            high = np.where(outside, high, middle)
        along, up = o[1] + high * dy, o[2] + high * dz
        hit = found & (np.abs(along) <= dtype(curtain.half_width_m)) & (up >= 0) & (up <= dtype(curtain.height_m))
        result[towards[chosen[hit]]] = high[hit]
    return result.reshape(rays.shape[1:])


def _curtain_normals(curtain: Curtain, points: np.ndarray) -> np.ndarray:
    """Unit normals (3, N), world frame, of the cloth at points (3, N) on it, towards the booth."""
    rotation = curtain.world_from_curtain[:3, :3].astype(np.float32)
    along = rotation[:, 1] @ (points - curtain.world_from_curtain[:3, 3].astype(np.float32)[:, None])
    wavenumber, phase = np.float32(2 * np.pi / curtain.fold_width_m), np.float32(curtain.phase_rad)
    slope = np.float32(curtain.fold_amplitude_m) * wavenumber * np.cos(wavenumber * along + phase)
    local = np.stack([np.ones_like(slope), -slope, np.zeros_like(slope)])
    return rotation @ (local / np.sqrt(1 + slope**2))


# --------------------------------------------------------------------------------------------
# Shading (colour)


def _face_material(primitive: Primitive, face: int) -> int:
    if isinstance(primitive, Box) and primitive.face_materials is not None and face < len(primitive.face_materials):
        return int(primitive.face_materials[face])
    return int(primitive.material)


def _shade(
    scene: tuple[Primitive, ...], cast: _Cast, world_from_camera: np.ndarray, effects: ColorEffects,
    booth: VirtualBooth,
) -> np.ndarray:
    """Linear colour (H, W, 3) float32 in [0, ~1] of a cast: Lambertian, with the cube's marker
    lines, and the cube's highlights when ``effects`` asks for them.

    Box faces have one normal and albedo each, looked up per pixel from the surface code; only
    cylinders (curved) and the cube (marker lines, gloss) are worked out pixel by pixel in their windows.
    """
    normal_table, albedo_table = _surface_tables(scene, effects.cube_albedo)
    highlights = None
    normals, albedo = normal_table[:, cast.surface], albedo_table[:, cast.surface]  # (3, H, W)
    origin = world_from_camera[:3, 3].astype(np.float32)[:, None, None]
    points = origin + np.where(np.isfinite(cast.t), cast.t, np.float32(0)) * cast.rays_world
    for index, r0, r1, c0, c1 in cast.windows:
        primitive = scene[index]
        if isinstance(primitive, Box) and primitive.material is not Material.CUBE:
            continue
        surface = cast.surface[r0:r1, c0:c1]
        mask = (surface >= index * FACES_PER_PRIMITIVE) & (surface < (index + 1) * FACES_PER_PRIMITIVE)
        window_points = points[:, r0:r1, c0:c1][:, mask]
        if isinstance(primitive, Cylinder):
            normals[:, r0:r1, c0:c1][:, mask] = _cylinder_normals(primitive, window_points)
        elif isinstance(primitive, Curtain):
            normals[:, r0:r1, c0:c1][:, mask] = _curtain_normals(primitive, window_points)
        else:
            faces = surface[mask] - index * FACES_PER_PRIMITIVE
            points_cube = apply_transform(invert_transform(primitive.world_from_box), window_points.T)
            ink = _on_marker_line(points_cube, faces)
            window_albedo = albedo[:, r0:r1, c0:c1][:, mask]
            window_albedo[:, ink] = MARKER_INK[:, None]
            albedo[:, r0:r1, c0:c1][:, mask] = window_albedo
            if effects.specular_strength:
                if highlights is None:
                    highlights = np.zeros(cast.t.shape, dtype=np.float32)
                gloss = _gloss(points_cube, faces, float(primitive.half_extents_m[0]), effects.gloss_spot_fraction)
                window_highlights = highlights[r0:r1, c0:c1]
                window_highlights[mask] = effects.specular_strength * gloss * _specular(
                    window_points, normals[:, r0:r1, c0:c1][:, mask], cast.rays_world[:, r0:r1, c0:c1][:, mask],
                    booth, effects.specular_exponent,
                )
    radiance = albedo * _light(points, normals, cast.rays_world)
    if highlights is not None:
        radiance = radiance + highlights  # white: a dielectric reflects the light's own colour
    return np.moveaxis(radiance, 0, -1)


def _surface_tables(
    scene: tuple[Primitive, ...], cube_albedo: tuple[float, float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Normal and albedo (3, codes + 1) of every surface code; the last column is "no surface"."""
    count = len(scene) * FACES_PER_PRIMITIVE
    normals = np.zeros((3, count + 1), dtype=np.float32)
    albedo = np.zeros((3, count + 1), dtype=np.float32)
    table = ALBEDO if cube_albedo is None else {**ALBEDO, Material.CUBE: cube_albedo}
    for index, primitive in enumerate(scene):
        codes = slice(index * FACES_PER_PRIMITIVE, index * FACES_PER_PRIMITIVE + len(FACE_NORMALS_CUBE))
        albedo[:, codes] = np.array([table[Material(_face_material(primitive, f))] for f in range(6)]).T
        if isinstance(primitive, Box):
            outward = primitive.world_from_box[:3, :3] @ FACE_NORMALS_CUBE.T
            normals[:, codes] = -outward if primitive.inside else outward
    return normals, albedo


def _cylinder_normals(cylinder: Cylinder, points: np.ndarray) -> np.ndarray:
    """Unit outward normals (3, N) of the cylinder's mantle at points (3, N)."""
    axis = (cylinder.end_m - cylinder.start_m) / np.linalg.norm(cylinder.end_m - cylinder.start_m)
    radial = points - cylinder.start_m.astype(np.float32)[:, None]
    along = sum(np.float32(axis[k]) * radial[k] for k in range(3))
    radial -= axis.astype(np.float32)[:, None] * along
    return radial / np.sqrt(radial[0] ** 2 + radial[1] ** 2 + radial[2] ** 2)


def _on_marker_line(points_cube: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which points (N, 3) in the cube frame lie on one of the marker's black curves, (N,) bool."""
    lines = marker_lines()[faces]  # (N, lines, 5)
    tangents = np.array(FACE_TANGENT_AXES)[faces]  # (N, 2)
    first = np.take_along_axis(points_cube, tangents[:, :1], axis=1)
    second = np.take_along_axis(points_cube, tangents[:, 1:], axis=1)
    across_first = lines[..., 0] == 0
    w = np.where(across_first, first, second)  # (N, lines): coordinate across the curve
    s = np.where(across_first, second, first)  # and along it
    offset, amplitude, wavenumber, phase = (lines[..., k] for k in range(1, 5))
    curve = offset + amplitude * np.sin(wavenumber * s + phase)
    slope = amplitude * wavenumber * np.cos(wavenumber * s + phase)
    distance = np.abs(w - curve) / np.sqrt(1 + slope**2)
    return np.any(distance < MARKER_LINE_HALF_WIDTH_M, axis=1)


def _light(points: np.ndarray, normals: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Irradiance factor (...) at points (3, ...) with normals (3, ...) seen along rays (3, ...)."""
    to_lamp = LAMP_POSITION_M.astype(np.float32).reshape(3, *([1] * (points.ndim - 1))) - points
    lamp = (normals * to_lamp).sum(axis=0) / np.sqrt((to_lamp**2).sum(axis=0))
    fill = -(normals * rays).sum(axis=0) / np.sqrt((rays**2).sum(axis=0))
    return np.float32(AMBIENT) + np.float32(LAMP) * np.maximum(lamp, 0) + np.float32(FILL) * np.maximum(fill, 0)


def _gloss(points_cube: np.ndarray, faces: np.ndarray, half_edge_m: float, spot_fraction: float) -> np.ndarray:
    """Gloss (N,) of the cube's paint at points (N, 3) in the cube frame on faces (N,)."""
    tangents = np.array(FACE_TANGENT_AXES)[faces]
    coordinates = np.take_along_axis(points_cube, tangents, axis=1)  # (N, 2) from -half to +half
    cells = np.clip(((coordinates / half_edge_m + 1) / 2 * GLOSS_GRID).astype(np.intp), 0, GLOSS_GRID - 1)
    return gloss_map(spot_fraction)[faces, cells[:, 0], cells[:, 1]].astype(np.float32)


def _specular(points: np.ndarray, normals: np.ndarray, rays: np.ndarray, booth: VirtualBooth,
              exponent: float) -> np.ndarray:
    """Blinn-Phong highlight (N,) at points (3, N) with normals (3, N) seen along rays (3, N),
    summed over the booth's highlight lights (``layout.highlight_lights``).

    With d = light - point, unit l = d / |d| and v (to the viewer): n . h = (n . l + n . v) /
    sqrt(2 + 2 l . v). n . d, v . d and |d|^2 expand into products of the (L, 3) lights with the
    (3, N) vectors: three small matrix products instead of (L, 3, N) arrays.
    """
    lights, intensities = highlight_lights(booth.scenario)
    lights = lights.astype(np.float32)
    to_viewer = -rays / np.sqrt(np.einsum("kn,kn->n", rays, rays))
    n_v = np.einsum("kn,kn->n", normals, to_viewer)
    distance = np.sqrt(
        np.einsum("lk,lk->l", lights, lights)[:, None] - 2 * (lights @ points) + np.einsum("kn,kn->n", points, points)
    )
    n_l = (lights @ normals - np.einsum("kn,kn->n", normals, points)) / distance
    l_v = (lights @ to_viewer - np.einsum("kn,kn->n", to_viewer, points)) / distance
    n_h = (n_l + n_v) / np.sqrt(np.maximum(2 + 2 * l_v, np.float32(1e-12)))
    # the power only where the lobe is visible at all (it is the costly part)
    lit = (n_l > 0) & (n_v[None, :] > 0) & (n_h > np.float32(SPECULAR_CUTOFF ** (1 / exponent)))
    lobe = np.zeros(n_h.shape, dtype=np.float32)
    lobe[lit] = n_h[lit] ** np.float32(exponent)
    return intensities.astype(np.float32) @ lobe


def _camera_response(linear: np.ndarray, camera: VirtualCamera, effects: ColorEffects) -> np.ndarray:
    """8-bit levels (H, W, 3) int16 from linear radiance (H, W, 3): the camera's gains and white
    balance, auto exposure, clipping at full well and the sRGB curve, as its ISP applies them."""
    gains = np.asarray(camera.color_gain, dtype=np.float32) * np.asarray(camera.white_balance_gain, dtype=np.float32)
    exposed = linear * gains
    if effects.auto_exposure:
        # metering on the median: it commutes with the tone curve, so the median encodes to the target
        luminance = exposed[::EXPOSURE_STRIDE_PX, ::EXPOSURE_STRIDE_PX] @ LUMA_WEIGHTS
        median = float(np.median(luminance))
        target = effects.exposure_target
        if effects.srgb_gamma:
            target = float(srgb_decode(np.float32(target)))
        if median > 0:
            exposed *= np.float32(np.clip(target / median, *EXPOSURE_GAIN_RANGE))
    clipped = np.clip(exposed, 0, 1)
    encoded = srgb_encode(clipped) if effects.srgb_gamma else clipped
    return np.rint(encoded * np.float32(COLOR_LEVELS)).astype(np.int16)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve (IEC 61966-2-1): linear [0, 1] -> encoded [0, 1], same dtype."""
    dtype = linear.dtype.type
    low = linear * dtype(12.92)
    high = dtype(1.055) * np.power(np.maximum(linear, dtype(SRGB_LINEAR_KNEE)), dtype(1 / 2.4)) - dtype(0.055)
    return np.where(linear <= dtype(SRGB_LINEAR_KNEE), low, high)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """Inverse of ``srgb_encode``: encoded [0, 1] -> linear [0, 1], same dtype."""
    dtype = np.asarray(encoded).dtype.type
    low = encoded / dtype(12.92)
    high = np.power((np.maximum(encoded, dtype(SRGB_ENCODED_KNEE)) + dtype(0.055)) / dtype(1.055), dtype(2.4))
    return np.where(encoded <= dtype(SRGB_ENCODED_KNEE), low, high)


def _color_frame(shaded_levels: np.ndarray, noise_table: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One colour frame (H, W, 3) uint8 from integer levels (H, W, 3) int16 and fresh noise.

    The noise is the sum of two uniform bytes mapped through ``noise_table`` (511,) int16:
    triangular, close to Gaussian, and several times cheaper than drawing normals.
    """
    pair = np.frombuffer(rng.bytes(2 * shaded_levels.size), dtype=np.uint8).reshape(2, *shaded_levels.shape)
    noisy = shaded_levels + noise_table[pair[0].astype(np.int16) + pair[1]]
    return np.clip(noisy, 0, COLOR_LEVELS, out=noisy).astype(np.uint8)


def _noise_table(sigma_levels: float) -> np.ndarray:
    """Integer colour noise (511,) int16 for each sum 0..510 of two uniform bytes."""
    sums = np.arange(2 * BYTE_MAX + 1, dtype=np.float64)
    return np.rint((sums - BYTE_MAX) * sigma_levels / BYTE_PAIR_STD).astype(np.int16)


# --------------------------------------------------------------------------------------------
# Depth faults


@dataclass(frozen=True, slots=True, eq=False)
class _DepthModel:
    """Everything about one camera's depth at one position that does not change between frames."""

    biased_m: np.ndarray  # (H, W) float32: disparity-shifted true depth x scale bias x (1 + fields)
    sigma_m: np.ndarray  # (H, W) float32 noise std
    invalid: np.ndarray  # (H, W) bool: no stereo match (left band) or no surface
    edge_rows: np.ndarray  # flat indices of depth-discontinuity pixels
    edge_low_m: np.ndarray  # and the nearest and farthest depth around each
    edge_high_m: np.ndarray
    flying_fraction: float
    hole_fraction: float
    hole_blob_px: float
    depth_units_m: float

    @classmethod
    def build(cls, booth: VirtualBooth, camera: VirtualCamera, true_m: np.ndarray) -> _DepthModel:
        noise, intrinsics = booth.scenario.noise, camera.depth_intrinsics
        no_surface = ~np.isfinite(true_m)
        true_m = np.where(no_surface, 0.0, true_m)
        factor = _depth_error_factor(
            camera.smooth_error_coeffs, camera.depth_scale_bias, intrinsics, camera.depth_error
        )
        biased = camera.depth_error.disparity_shifted_m(true_m) * factor
        with np.errstate(divide="ignore"):
            band_px = np.where(true_m > 0, intrinsics.fx * camera.stereo_baseline_m / true_m, np.inf)
        invalid = no_surface | (np.arange(intrinsics.width)[None, :] < band_px)
        high = cv2.dilate(biased, np.ones((3, 3), np.uint8))
        low = cv2.erode(biased, np.ones((3, 3), np.uint8))
        edges = np.flatnonzero((high - low > FLYING_JUMP_M) & ~invalid)
        return cls(
            biased_m=biased,
            sigma_m=(noise.depth_sigma_at_1m_m * true_m**2).astype(np.float32),
            invalid=invalid,
            edge_rows=edges,
            edge_low_m=low.ravel()[edges],
            edge_high_m=high.ravel()[edges],
            flying_fraction=noise.flying_pixel_fraction,
            hole_fraction=noise.hole_fraction,
            hole_blob_px=noise.hole_blob_px,
            depth_units_m=booth.scenario.depth.depth_units_m,
        )

    def frame(self, rng: np.random.Generator) -> np.ndarray:
        """One depth frame (H, W) uint16 with fresh noise, flying pixels and holes."""
        depth = self.biased_m + self.sigma_m * rng.standard_normal(self.biased_m.shape, dtype=np.float32)
        flat = depth.reshape(-1)
        flying = rng.random(len(self.edge_rows)) < self.flying_fraction
        mix = rng.random(int(flying.sum())).astype(np.float32)
        low, high = self.edge_low_m[flying], self.edge_high_m[flying]
        flat[self.edge_rows[flying]] = low + mix * (high - low)
        depth[self.invalid | self._holes(rng)] = 0.0
        units = np.rint(depth / np.float32(self.depth_units_m))
        return np.clip(units, 0, DEPTH_MAX_UNITS).astype(np.uint16)

    def _holes(self, rng: np.random.Generator) -> np.ndarray:
        height, width = self.biased_m.shape
        if self.hole_fraction <= 0:
            return np.zeros((height, width), dtype=bool)
        coarse_shape = (max(int(height / self.hole_blob_px), 2), max(int(width / self.hole_blob_px), 2))
        coarse = rng.standard_normal(coarse_shape, dtype=np.float32)
        field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        blob_fraction = self.hole_fraction * (1 - SALT_HOLE_SHARE)
        sample = field[::HOLE_QUANTILE_STRIDE, ::HOLE_QUANTILE_STRIDE].ravel()
        threshold = np.partition(sample, len(sample) - 1 - int(blob_fraction * len(sample)))[
            len(sample) - 1 - int(blob_fraction * len(sample))
        ]
        salt = rng.random((height, width), dtype=np.float32) < self.hole_fraction * SALT_HOLE_SHARE
        return (field > threshold) | salt


@lru_cache(maxsize=16)
def _depth_error_factor(
    coeffs: tuple[tuple[float, ...], ...], bias: float, intrinsics: Intrinsics, shapes: CameraDepthError
) -> np.ndarray:
    """Recorded / disparity-shifted depth (H, W) float32: scale bias x (1 + smooth error + the
    other fields); fixed per camera."""
    u = np.arange(intrinsics.width) / (intrinsics.width - 1)
    v = np.arange(intrinsics.height) / (intrinsics.height - 1)
    field = smooth_error_field(coeffs, u[None, :], v[:, None])
    if shapes.has_field:  # (without, the sum is left alone: off renders bit-identical to before)
        columns, rows = np.arange(intrinsics.width, dtype=np.float64), np.arange(intrinsics.height, dtype=np.float64)
        field = field + shapes.field(columns[None, :], rows[:, None])
    factor = (bias * (1 + field)).astype(np.float32)
    factor.setflags(write=False)
    return factor


def _stream(images: tuple[np.ndarray, ...], fps: int, start_ms: float, rng: np.random.Generator) -> StreamFrames:
    first = int(rng.integers(1, FRAME_NUMBER_START_MAX))
    period_ms = 1000.0 / fps
    return StreamFrames(
        images=images,
        timestamps_ms=tuple(float(start_ms + k * period_ms) for k in range(len(images))),
        frame_numbers=tuple(first + k for k in range(len(images))),
        fps=fps,
    )

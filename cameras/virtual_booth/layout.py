"""The virtual booth's geometry: camera poses and calibrations, cube positions and the scene.

World frame: z up, origin on the floor at the booth's centre, metres. Pillar ``col`` 1..4 stands at
the floor corners counter-clockwise from (-x, -y); row 1 is the top row. Each camera's frame is its
depth sensor's (librealsense: x right, y down, z forward). Cameras are mounted in portrait: the
image's x axis (columns) points down in the world.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibration.camera_model import Distortion, Intrinsics, project
from calibration.observation import CORNER_SIGNS, FACE_NORMALS_CUBE
from calibration.transforms import apply_transform, invert_transform, make_transform
from cameras.errors import CameraError
from cameras.recording import DeviceInfo
from cameras.virtual_booth.scenario import Scenario

SERIAL_PREFIX = "21362207"  # a D415 serial prefix; row and column complete it
DEVICE_NAME = "Intel RealSense D415"
WORLD_UP = np.array([0.0, 0.0, 1.0])
PILLAR_HALF_WIDTH_M = 0.04  # 80 mm aluminium profile
PILLAR_HEIGHT_M = 2.2
CEILING_HEIGHT_M = 2.4
WALL_CLEARANCE_M = 0.12  # enclosure walls stand this far outside the pillars' centres
MOUNT_INSET_M = 0.09  # bracket: optical centre this far from the pillar's centre, towards the booth axis
# D415 housing (99 x 23 x 20 mm) in the depth frame: the depth origin (left imager) is 22.5 mm
# from the housing's centre along the baseline, the front glass just ahead of the imager.
HOUSING_CENTRE_DEPTH_M = np.array([0.0225, 0.0, -0.011])
HOUSING_HALF_EXTENTS_M = np.array([0.0495, 0.0115, 0.010])
FOCAL_JITTER = 0.004  # relative unit-to-unit spread of focal lengths
PRINCIPAL_JITTER = 0.004  # unit-to-unit principal point spread, as a fraction of image width
WHITE_BALANCE_SHARE = 1 / 3  # per-channel gain spread relative to the common exposure spread
COLOR_ROTATION_MAX_DEG = 0.3  # factory depth-to-colour rotation is small
SMOOTH_ERROR_ORDER = 2  # highest cosine order of the smooth depth error field (low frequency)
MIN_FACE_COS = 0.17  # a face counts as seen when viewed at >= ~10 deg from grazing
IMAGE_MARGIN_PX = 2  # a cube counts as in view when its corners are this far inside the image
# Hard-mode clutter
OCCLUDER_ALONG = (0.35, 0.55)  # occluding rod's place on the line from booth centre to a pillar
OCCLUDER_ACROSS_M = 0.06  # and its sideways offset from that line
DISTRACTOR_BOX_HALF_M = np.array([0.12, 0.08, 0.07])  # a green storage box on the floor
DISTRACTOR_BOX_RADIUS_M = 0.68  # its distance from the booth axis, towards a long wall's middle
DISTRACTOR_BOX_SHIFT_M = 0.03  # and its random shift along that wall
DISTRACTOR_YAW_MAX_DEG = 15.0
TOWEL_HALF_M = np.array([0.006, 0.17, 0.18])  # a green towel hung on a short wall
TOWEL_GAP_M = 0.002  # between towel and wall
TOWEL_SHIFT_M = 0.05  # random shift along the wall: further out, it is behind the cube for some views
TOWEL_HEIGHT_M = (0.9, 1.4)  # centre height
# Lights that make highlights: the ceiling lamp and an LED strip down the inner face of every
# pillar, sampled as points (the diffuse shading's ambient and fill stand in for their spread light).
CEILING_LAMP_M = np.array([0.0, 0.0, 2.35])
CEILING_LAMP_INTENSITY = 0.5
STRIP_HEIGHTS_M = (0.3, 2.1)
STRIP_POINTS = 13
STRIP_INTENSITY = 0.3  # each strip in all, relative to the ceiling lamp's 0.5
STRIP_INSET_M = 0.05  # in front of the pillar's centre, towards the booth axis
# The cube's paint: matte, with shiny spots (a fixed map per face); elsewhere a tenth as glossy.
GLOSS_SEED = 2025
GLOSS_GRID = 64  # cells across a face
GLOSS_SPOT_CELLS = 3.0  # blur of the spot field (cells): spots of a few centimetres
MATTE_GLOSS = 0.1
# Planckian locus (Kim et al. 2002, cubic fits of CIE 1931 xy, 1667-25000 K) and CIE XYZ -> linear sRGB
PLANCK_RANGE_K = (1667.0, 25000.0)
XYZ_TO_LINEAR_SRGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
MIRED = 1e6  # mired = 1e6 / kelvin
# Scene variations
SIDES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0)}  # wall -> (axis, sign)
STAND_HEIGHT_M = 2.0  # a light or microphone stand
DESK_HALF_M = np.array([0.35, 0.7, 0.375])  # a desk beyond an open side: 0.7 x 1.4 x 0.75 m
SHELF_HALF_M = np.array([0.2, 0.5, 0.9])  # a shelf against the room's far wall
FURNITURE_GAP_M = 0.02
FURNITURE_SPREAD = 0.8  # furniture stands within this share of the booth's width from its axis
PERSON_WALL_CLEARANCE_M = 0.25  # a person's centre stays this far inside the walls
PERSON_TORSO_HALF_M = np.array([0.11, 0.19, 0.3])  # facing +x in its own frame: depth, width, height
PERSON_TORSO_CENTRE_M = 1.15
# The cube's marker: thin black curvy lines, the same physical cube in every scenario.
MARKER_SEED = 2024
MARKER_LINES_PER_FACE = 3
MARKER_LINE_HALF_WIDTH_M = 0.0025


@dataclass(frozen=True, slots=True)
class CameraModelSpec:
    """What a RealSense model fixes for the virtual booth: name, serial prefix, stereo baseline (m)."""

    name: str
    serial_prefix: str
    stereo_baseline_m: float


CAMERA_MODELS = {
    "D415": CameraModelSpec(DEVICE_NAME, SERIAL_PREFIX, 0.055),
    "D435": CameraModelSpec("Intel RealSense D435", "72861207", 0.050),  # prefix as the real D435 fixture's
}
# Each depth-error shape draws from its own random stream per camera (seed, stream, row, col), so
# switching one on changes neither the booth's other draws nor the other shapes' draws.
DEPTH_ERROR_STREAM = 15
DISPARITY_STREAM, TILT_STREAM, RIPPLE_STREAM, BOWL_STREAM, PATTERN_STREAM = range(5)
COLOR_STREAM = 16  # the colour effects' per-camera draws, likewise apart
SCENE_STREAM = 17  # and the scene variations' (people, stands, curtains, furniture)
PERSON_STREAM, STATIC_STREAM = range(2)
DISPARITY_MIN_SHARE = 0.5  # a disparity offset's magnitude is drawn in [share, 1] x its amplitude
# autocorrelation of white noise blurred with a Gaussian of std s is a Gaussian of std s sqrt(2),
# whose full width at half maximum is 2 sqrt(2 ln 2) sqrt(2) s
PATTERN_FWHM_PER_SIGMA = 2 * np.sqrt(2 * np.log(2)) * np.sqrt(2)


class Material(IntEnum):
    """Surface kinds; the renderer maps each to a colour."""

    FLOOR = 0
    WALL = 1
    CEILING = 2
    PILLAR = 3
    HOUSING = 4
    TRIPOD = 5
    CUBE = 6
    DISTRACTOR = 7
    OCCLUDER = 8
    CURTAIN = 9
    CLOTHES = 10
    SKIN = 11
    FURNITURE = 12


PERSON_LIMBS = (  # (lateral offset m, radius m, bottom m, top m, material): legs, arms, neck and head
    (-0.1, 0.075, 0.0, 0.86, Material.CLOTHES),
    (0.1, 0.075, 0.0, 0.86, Material.CLOTHES),
    (-0.245, 0.045, 0.8, 1.43, Material.CLOTHES),
    (0.245, 0.045, 0.8, 1.43, Material.CLOTHES),
    (0.0, 0.05, 1.45, 1.52, Material.SKIN),
    (0.0, 0.095, 1.52, 1.74, Material.SKIN),
)


@dataclass(frozen=True, slots=True, eq=False)
class Box:
    """An oriented box: ``world_from_box`` (4, 4) places its centre, ``half_extents_m`` (3,).

    ``inside`` boxes are seen from within (the enclosure); ``face_materials`` (6, in the order
    +x, -x, +y, -y, +z, -z) override ``material`` per face; ``owner`` is the serial of the camera
    the box houses (a camera does not see its own housing).
    """

    world_from_box: np.ndarray
    half_extents_m: np.ndarray
    material: Material
    inside: bool = False
    face_materials: tuple[Material, ...] | None = None
    owner: str = ""

    def corners_world(self) -> np.ndarray:
        """Corners (8, 3) in the world frame, metres."""
        return apply_transform(self.world_from_box, CORNER_SIGNS * self.half_extents_m)


@dataclass(frozen=True, slots=True, eq=False)
class Cylinder:
    """A finite cylinder (no caps) from ``start_m`` to ``end_m`` (3,) world, radius in metres."""

    start_m: np.ndarray
    end_m: np.ndarray
    radius_m: float
    material: Material

    def corners_world(self) -> np.ndarray:
        """Corners (8, 3) of an axis-aligned box around the cylinder, world frame, metres."""
        low = np.minimum(self.start_m, self.end_m) - self.radius_m
        high = np.maximum(self.start_m, self.end_m) + self.radius_m
        return low + (CORNER_SIGNS + 1) / 2 * (high - low)


@dataclass(frozen=True, slots=True, eq=False)
class Curtain:
    """A hanging curtain with vertical folds: in its own frame (``world_from_curtain`` (4, 4):
    x across the curtain towards the booth, y along it, z up, origin at its mid-line on the floor)
    the cloth is ``x = fold_amplitude_m sin(2 pi y / fold_width_m + phase_rad)`` for |y| up to
    ``half_width_m`` and z from 0 to ``height_m``. Metres, radians."""

    world_from_curtain: np.ndarray
    half_width_m: float
    height_m: float
    fold_amplitude_m: float
    fold_width_m: float
    phase_rad: float
    material: Material = Material.CURTAIN

    def corners_world(self) -> np.ndarray:
        """Corners (8, 3) of the box the cloth fills, world frame, metres."""
        half = np.array([self.fold_amplitude_m, self.half_width_m, self.height_m / 2])
        return apply_transform(self.world_from_curtain, CORNER_SIGNS * half + [0.0, 0.0, self.height_m / 2])

    def offset_m(self, along_m: np.ndarray) -> np.ndarray:
        """The cloth's x (towards the booth) at positions ``along_m`` along it, curtain frame."""
        return self.fold_amplitude_m * np.sin(2 * np.pi / self.fold_width_m * along_m + self.phase_rad)


Primitive = Box | Cylinder | Curtain


@dataclass(frozen=True, slots=True)
class CameraDepthError:
    """One camera's draw of the depth-error shapes of ``scenario.DepthError`` (all zero: none).

    Pixel coordinates (u, v) are depth-image columns and rows. The fields, each zero-mean over the
    image, add up to a relative error ``e(u, v)``; recorded depth is
    ``bias x (1 + smooth + e) x f B / (f B / z + disparity_offset_px)``:

    - tilt: ``tilt_per_px . ((u, v) - image centre)``;
    - ripple: ``ripple_amplitude x (sin(k . (u, v) + phase) - ripple_mean)``, k in rad/px;
    - bowl: ``bowl_per_px2 x (|(u, v) - bowl_centre_px|^2 - bowl_mean_px2)``;
    - pattern: ``pattern_rms x`` the unit-RMS ``fixed_pattern(pattern_seed, pattern_blob_px, W, H)``.
    """

    disparity_offset_px: float = 0.0
    focal_baseline_px_m: float = 1.0  # f B: disparity (px) x depth (m)
    tilt_per_px: tuple[float, float] = (0.0, 0.0)
    image_centre_px: tuple[float, float] = (0.0, 0.0)
    ripple_amplitude: float = 0.0
    ripple_wavevector_rad_per_px: tuple[float, float] = (0.0, 0.0)
    ripple_phase_rad: float = 0.0
    ripple_mean: float = 0.0
    bowl_per_px2: float = 0.0
    bowl_centre_px: tuple[float, float] = (0.0, 0.0)
    bowl_mean_px2: float = 0.0
    pattern_rms: float = 0.0
    pattern_blob_px: float = 0.0
    pattern_seed: int = 0
    image_size_px: tuple[int, int] = (0, 0)  # (W, H) the pattern is defined on

    @property
    def has_field(self) -> bool:
        """Whether any field (tilt, ripple, bowl, pattern) is on."""
        return any((any(self.tilt_per_px), self.ripple_amplitude, self.bowl_per_px2, self.pattern_rms))

    def field(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Relative error e (broadcast shape of u, v) of the fields at pixel coordinates.

        The pattern is defined at pixel centres and interpolated bilinearly in between."""
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        total = np.zeros(np.broadcast_shapes(u.shape, v.shape))
        du, dv = u - self.image_centre_px[0], v - self.image_centre_px[1]
        if any(self.tilt_per_px):
            total = total + self.tilt_per_px[0] * du + self.tilt_per_px[1] * dv
        if self.ripple_amplitude:
            k_u, k_v = self.ripple_wavevector_rad_per_px
            wave = np.sin(k_u * u + k_v * v + self.ripple_phase_rad)
            total = total + self.ripple_amplitude * (wave - self.ripple_mean)
        if self.bowl_per_px2:
            squared = (u - self.bowl_centre_px[0]) ** 2 + (v - self.bowl_centre_px[1]) ** 2
            total = total + self.bowl_per_px2 * (squared - self.bowl_mean_px2)
        if self.pattern_rms:
            pattern = fixed_pattern(self.pattern_seed, self.pattern_blob_px, *self.image_size_px)
            total = total + self.pattern_rms * _bilinear(pattern, *np.broadcast_arrays(u, v))
        return total

    def disparity_shifted_m(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth (same shape, same dtype) after the disparity offset: ``z / (1 + d z / (f B))``."""
        if not self.disparity_offset_px:
            return depth_m
        ratio = self.disparity_offset_px / self.focal_baseline_px_m
        return depth_m / (1 + ratio * depth_m)

    def to_dict(self) -> dict[str, object]:
        """Plain-JSON description (ground truth)."""
        return {
            "disparity_offset_px": self.disparity_offset_px,
            "focal_baseline_px_m": self.focal_baseline_px_m,
            "tilt_per_px": list(self.tilt_per_px),
            "image_centre_px": list(self.image_centre_px),
            "ripple_amplitude": self.ripple_amplitude,
            "ripple_wavevector_rad_per_px": list(self.ripple_wavevector_rad_per_px),
            "ripple_phase_rad": self.ripple_phase_rad,
            "ripple_mean": self.ripple_mean,
            "bowl_per_px2": self.bowl_per_px2,
            "bowl_centre_px": list(self.bowl_centre_px),
            "bowl_mean_px2": self.bowl_mean_px2,
            "pattern_rms": self.pattern_rms,
            "pattern_blob_px": self.pattern_blob_px,
            "pattern_seed": self.pattern_seed,
            "image_size_px": list(self.image_size_px),
        }


@lru_cache(maxsize=32)
def fixed_pattern(seed: int, blob_px: float, width: int, height: int) -> np.ndarray:
    """A camera's fixed depth pattern (H, W) float64, zero mean and unit RMS over the image:
    white noise blurred so its autocorrelation is ``blob_px`` wide at half maximum. Read-only."""
    noise = np.random.default_rng(seed).standard_normal((height, width))
    sigma = blob_px / PATTERN_FWHM_PER_SIGMA
    pattern = cv2.GaussianBlur(noise, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    pattern -= pattern.mean()
    pattern /= np.sqrt(np.mean(pattern**2))
    pattern.setflags(write=False)
    return pattern


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of image (H, W) at pixel coordinates u (columns), v (rows), clamped to it."""
    height, width = image.shape
    u = np.clip(u, 0, width - 1)
    v = np.clip(v, 0, height - 1)
    u0 = np.minimum(np.floor(u).astype(np.intp), width - 2)
    v0 = np.minimum(np.floor(v).astype(np.intp), height - 2)
    fu, fv = u - u0, v - v0
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv


@dataclass(frozen=True, slots=True, eq=False)
class VirtualCamera:
    """One virtual D415 with its true pose, calibration and faults.

    ``world_from_depth`` (4, 4) is the true pose; ``color_from_depth`` (4, 4) maps depth-frame to
    colour-frame points. Recorded depth = true depth x ``depth_scale_bias`` x (1 + smooth error
    + the fields of ``depth_error``), after ``depth_error``'s disparity offset; the smooth error is
    ``sum c[i][j] cos(i pi u/(W-1)) cos(j pi v/(H-1))`` over depth pixels (u, v) with
    ``smooth_error_coeffs`` c (zero mean over the image). ``color_gain`` multiplies R, G, B.
    ``stereo_baseline_m``: the distance between the two imagers (the left one is the depth origin).
    ``white_balance_mired``: how far (mired) its auto white balance misjudged the booth light, and
    ``white_balance_gain`` the per-channel gains (G = 1) that results in (on top of ``color_gain``).
    """

    serial: str
    row: int
    col: int
    device: DeviceInfo
    world_from_depth: np.ndarray
    depth_intrinsics: Intrinsics
    color_intrinsics: Intrinsics
    color_from_depth: np.ndarray
    depth_scale_bias: float
    smooth_error_coeffs: tuple[tuple[float, ...], ...]
    color_gain: tuple[float, float, float]
    stereo_baseline_m: float = CAMERA_MODELS["D415"].stereo_baseline_m
    depth_error: CameraDepthError = CameraDepthError()
    white_balance_mired: float = 0.0
    white_balance_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def world_from_color(self) -> np.ndarray:
        """Pose (4, 4) of the colour sensor in the world."""
        return self.world_from_depth @ invert_transform(self.color_from_depth)

    def smooth_error(self, pixels: np.ndarray) -> np.ndarray:
        """Relative depth error (N,) of the smooth field at depth pixels (N, 2) (column, row)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        u = pixels[:, 0] / (self.depth_intrinsics.width - 1)
        v = pixels[:, 1] / (self.depth_intrinsics.height - 1)
        return smooth_error_field(self.smooth_error_coeffs, u, v)

    def depth_error_factor(self, pixels: np.ndarray) -> np.ndarray:
        """Recorded / disparity-shifted depth (N,) at depth pixels (N, 2) (column, row): the scale
        bias times (1 + smooth error + the other fields)."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        return self.depth_scale_bias * (
            1 + self.smooth_error(pixels) + self.depth_error.field(pixels[:, 0], pixels[:, 1])
        )

    def recorded_depth_m(self, true_depth_m: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """The depth (N,) metres this camera records, without noise, for true z-depths (N,) at
        depth pixels (N, 2): every fixed fault (disparity offset, scale bias, fields) applied."""
        true_depth_m = np.asarray(true_depth_m, dtype=np.float64)
        return self.depth_error.disparity_shifted_m(true_depth_m) * self.depth_error_factor(pixels)


def smooth_error_field(coeffs: tuple[tuple[float, ...], ...], u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Evaluate ``sum c[i][j] cos(i pi u) cos(j pi v)`` at normalised coordinates in [0, 1].

    ``u`` and ``v`` broadcast against each other (pass a column and a row for a whole image).
    """
    order = len(coeffs)
    cos_u = [np.cos(i * np.pi * u) for i in range(order)]
    cos_v = [np.cos(j * np.pi * v) for j in range(order)]
    total = np.zeros(np.broadcast_shapes(np.shape(u), np.shape(v)))
    for i in range(order):
        for j in range(order):
            if coeffs[i][j] != 0.0:
                total = total + coeffs[i][j] * cos_u[i] * cos_v[j]
    return total


@dataclass(frozen=True, slots=True, eq=False)
class CubePosition:
    """One placement of the cube: ``name`` ``h<NN>-c<K>``, centre height above the floor in
    metres, ``world_from_cube`` (4, 4) (cube frame of ``calibration.observation``, +z up), the
    serials of cameras that did not record it, and where a person stands beside the cube, if one
    does: ``person_pose`` (x m, y m, yaw rad) on the floor, facing the cube."""

    name: str
    height_index: int
    capture: int
    height_m: float
    world_from_cube: np.ndarray
    missing_serials: frozenset[str]
    person_pose: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True, eq=False)
class VirtualBooth:
    """A booth instance: scenario, cameras (row-major, top row first), cube positions and the
    static scene (enclosure, pillars, housings, clutter). Deterministic for its ``seed``."""

    scenario: Scenario
    seed: int
    cameras: tuple[VirtualCamera, ...]
    positions: tuple[CubePosition, ...]
    static_scene: tuple[Primitive, ...]

    def with_camera_moved(self, serial: str, depth_from_moved: np.ndarray) -> VirtualBooth:
        """The booth after camera ``serial`` was knocked: its pose becomes ``world_from_depth @
        depth_from_moved`` (4, 4; metres) and its housing moves with it. Everything else, the
        cube positions and the seed included, stays as it was, so renders differ only by the move."""
        camera = self.camera(serial)
        moved = dataclasses.replace(camera, world_from_depth=camera.world_from_depth @ np.asarray(depth_from_moved))
        cameras = tuple(moved if c.serial == serial else c for c in self.cameras)
        housing = _housings((moved,))[0]
        static = tuple(
            housing if isinstance(p, Box) and p.material is Material.HOUSING and p.owner == serial else p
            for p in self.static_scene
        )
        return dataclasses.replace(self, cameras=cameras, static_scene=static)

    @property
    def rows(self) -> tuple[tuple[str, ...], ...]:
        """Serials per row, top row first."""
        return tuple(tuple(c.serial for c in self.cameras if c.row == row) for row in range(1, self.scenario.rows + 1))

    @property
    def reference_serial(self) -> str:
        """The reference camera: row 1, column 1."""
        return self.rows[0][0]

    def camera(self, serial: str) -> VirtualCamera:
        """The camera with this serial; ``CameraError`` if there is none."""
        for camera in self.cameras:
            if camera.serial == serial:
                return camera
        raise CameraError(f"virtual booth: no camera {serial!r}; cameras: {', '.join(self.rows[0])}, ...")

    def position(self, name: str) -> CubePosition:
        """The cube position with this name; ``CameraError`` if there is none."""
        for position in self.positions:
            if position.name == name:
                return position
        raise CameraError(f"virtual booth: no position {name!r}; positions: {self.positions[0].name}, ...")

    def scene(self, position_name: str) -> tuple[Primitive, ...]:
        """Every primitive in the booth with the cube and its tripod at this position."""
        position = self.position(position_name)
        return self.static_scene + cube_and_tripod(self.scenario, position) + person(position)

    def reference_from_camera(self, serial: str) -> np.ndarray:
        """True ``T_reference_from_camera`` (4, 4) of one camera."""
        world_from_reference = self.camera(self.reference_serial).world_from_depth
        return invert_transform(world_from_reference) @ self.camera(serial).world_from_depth

    def sees_three_faces(self, serial: str, position_name: str) -> bool:
        """True when the camera recorded this position with the whole cube in its depth image and
        three faces turned towards it by at least ``MIN_FACE_COS`` (occluders not considered)."""
        position = self.position(position_name)
        if serial in position.missing_serials:
            return False
        camera = self.camera(serial)
        depth_from_cube = invert_transform(camera.world_from_depth) @ position.world_from_cube
        corners = apply_transform(depth_from_cube, CORNER_SIGNS * self.scenario.cube.edge_m / 2)
        if np.any(corners[:, 2] <= 0):
            return False
        pixels = project(camera.depth_intrinsics, corners)
        size = np.array([camera.depth_intrinsics.width, camera.depth_intrinsics.height])
        if np.any(pixels < IMAGE_MARGIN_PX) or np.any(pixels > size - 1 - IMAGE_MARGIN_PX):
            return False
        return bool(np.count_nonzero(face_cosines(depth_from_cube, self.scenario.cube.edge_m) >= MIN_FACE_COS) == 3)

    def ground_truth(self) -> dict[str, object]:
        """JSON-serialisable truth: poses, cube poses, depth scales and faults (see module doc)."""
        reference = self.camera(self.reference_serial)
        reference_from_world = invert_transform(reference.world_from_depth)
        serials = [c.serial for c in self.cameras]
        return {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "units": "metres",
            "reference_camera": self.reference_serial,
            "rows": [list(row) for row in self.rows],
            "cube_edge_m": self.scenario.cube.edge_m,
            "T_reference_from_camera": {s: self.reference_from_camera(s).tolist() for s in serials},
            "T_world_from_camera": {c.serial: c.world_from_depth.tolist() for c in self.cameras},
            "T_world_from_cube": {p.name: p.world_from_cube.tolist() for p in self.positions},
            "T_reference_from_cube": {
                p.name: (reference_from_world @ p.world_from_cube).tolist() for p in self.positions
            },
            "depth_scale_true": {c.serial: 1.0 / c.depth_scale_bias for c in self.cameras},
            "smooth_depth_error": {
                "model": "sum c[i][j] cos(i pi u/(W-1)) cos(j pi v/(H-1)), relative, depth pixels",
                "coeffs": {c.serial: [list(r) for r in c.smooth_error_coeffs] for c in self.cameras},
            },
            "depth_error": {
                "model": "recorded z = bias (1 + smooth + e(u, v)) f B / (f B / z + d); "
                "see cameras.virtual_booth.layout.CameraDepthError",
                "stereo_baseline_m": {c.serial: c.stereo_baseline_m for c in self.cameras},
                "cameras": {c.serial: c.depth_error.to_dict() for c in self.cameras},
            },
            "color": {
                c.serial: {
                    "gain": list(c.color_gain),
                    "white_balance_mired": c.white_balance_mired,
                    "white_balance_gain": list(c.white_balance_gain),
                }
                for c in self.cameras
            },
            "scene": {
                "orientation": self.scenario.orientation,
                "curtain_sides": list(self.scenario.walls.curtain_sides),
                "open_sides": list(self.scenario.walls.open_sides),
                "flat_planes": "floor, ceiling and the walls of sides neither curtained nor open",
                "person_pose": {p.name: list(p.person_pose) for p in self.positions if p.person_pose is not None},
            },
            "missing": {p.name: sorted(p.missing_serials) for p in self.positions if p.missing_serials},
            "three_face_views": {
                p.name: [s for s in serials if self.sees_three_faces(s, p.name)] for p in self.positions
            },
        }


def face_cosines(camera_from_cube: np.ndarray, edge_m: float) -> np.ndarray:
    """Cosines (6,) between each face's outward normal and the direction from it to the camera."""
    centres = apply_transform(camera_from_cube, FACE_NORMALS_CUBE * edge_m / 2)
    normals = FACE_NORMALS_CUBE @ camera_from_cube[:3, :3].T
    to_camera = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", normals, to_camera)


# --------------------------------------------------------------------------------------------
# Building


def build_booth(scenario: Scenario, seed: int) -> VirtualBooth:
    """Build the booth for a scenario: perturbed camera poses, per-unit calibrations and faults,
    cube positions and clutter. The same seed always gives the same booth."""
    rng = np.random.default_rng(seed)
    cameras = tuple(
        _build_camera(scenario, seed, row, col, rng)
        for row in range(1, scenario.rows + 1)
        for col in range(1, scenario.cameras_per_row + 1)
    )
    positions = _build_positions(scenario, [c.serial for c in cameras], rng)
    positions = _place_people(scenario, positions, np.random.default_rng([seed, SCENE_STREAM, PERSON_STREAM]))
    static = _enclosure(scenario) + _pillars(scenario) + _housings(cameras) + _clutter(scenario, rng)
    static += _scene_variations(scenario, np.random.default_rng([seed, SCENE_STREAM, STATIC_STREAM]))
    return VirtualBooth(scenario=scenario, seed=seed, cameras=cameras, positions=positions, static_scene=static)


def pillar_xy(scenario: Scenario, col: int) -> np.ndarray:
    """Floor position (2,) of pillar ``col`` (1..4), counter-clockwise from (-x, -y), metres."""
    signs = ((-1, -1), (1, -1), (1, 1), (-1, 1))[col - 1]
    return np.array(signs, dtype=np.float64) * np.asarray(scenario.booth_size_m) / 2


def _build_camera(scenario: Scenario, seed: int, row: int, col: int, rng: np.random.Generator) -> VirtualCamera:
    model = CAMERA_MODELS[scenario.camera_model]
    serial = f"{model.serial_prefix}{row:02d}{col:02d}"
    world_from_depth = _camera_pose(scenario, row, col, rng)
    depth = scenario.depth
    depth_intrinsics = _intrinsics(depth.width, depth.height, depth.hfov_deg, Distortion.NONE, (0.0,) * 5, rng)
    color = scenario.color
    color_intrinsics = _intrinsics(color.width, color.height, color.hfov_deg, color.distortion, color.coeffs, rng)
    noise = scenario.noise
    return VirtualCamera(
        serial=serial,
        row=row,
        col=col,
        device=DeviceInfo(serial=serial, name=model.name),
        world_from_depth=world_from_depth,
        depth_intrinsics=depth_intrinsics,
        color_intrinsics=color_intrinsics,
        color_from_depth=_color_from_depth(scenario.color.offset_m, rng),
        depth_scale_bias=float(1 + rng.uniform(-1, 1) * noise.depth_scale_bias_max),
        smooth_error_coeffs=_smooth_error_coeffs(noise.smooth_error_rms, rng),
        color_gain=_color_gain(noise.color_gain_max, rng),
        stereo_baseline_m=model.stereo_baseline_m,
        depth_error=_draw_depth_error(scenario, depth_intrinsics, model.stereo_baseline_m, (seed, row, col)),
        **_draw_white_balance(scenario, np.random.default_rng([seed, COLOR_STREAM, row, col])),
    )


def _draw_white_balance(scenario: Scenario, rng: np.random.Generator) -> dict[str, object]:
    effects = scenario.color_effects
    if not effects.white_balance_mired:
        return {}
    error_mired = float(rng.uniform(-1, 1) * effects.white_balance_mired)
    assumed_k = MIRED / (MIRED / effects.light_cct_k + error_mired)
    gain = white_balance_gain(effects.light_cct_k, assumed_k)
    return {"white_balance_mired": error_mired, "white_balance_gain": gain}


def planckian_rgb(cct_k: float) -> np.ndarray:
    """Linear sRGB (3,) of a black body at ``cct_k`` kelvin, green = 1 (Kim et al.'s locus fit)."""
    t = float(np.clip(cct_k, *PLANCK_RANGE_K))
    if t <= 4000:
        x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
    if t <= 2222:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif t <= 4000:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    rgb = XYZ_TO_LINEAR_SRGB @ np.array([x / y, 1.0, (1 - x - y) / y])
    return rgb / rgb[1]


def white_balance_gain(light_k: float, assumed_k: float) -> tuple[float, float, float]:
    """Per-channel gains (G = 1) of a camera that balanced for ``assumed_k`` under ``light_k``:
    grey comes out with the light's colour divided by the assumed one's."""
    gain = planckian_rgb(light_k) / planckian_rgb(assumed_k)
    return (float(gain[0]), 1.0, float(gain[2]))


def highlight_lights(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Point lights that make highlights: positions (L, 3) world metres and intensities (L,)."""
    positions, intensities = [CEILING_LAMP_M], [CEILING_LAMP_INTENSITY]
    for col in range(1, scenario.cameras_per_row + 1):
        pillar = pillar_xy(scenario, col)
        foot = pillar - pillar / np.linalg.norm(pillar) * STRIP_INSET_M
        for height in np.linspace(*STRIP_HEIGHTS_M, STRIP_POINTS):
            positions.append(np.append(foot, height))
            intensities.append(STRIP_INTENSITY / STRIP_POINTS)
    return np.array(positions), np.array(intensities)


@lru_cache(maxsize=4)
def gloss_map(spot_fraction: float) -> np.ndarray:
    """The cube paint's gloss (6 faces, GLOSS_GRID, GLOSS_GRID) in [MATTE_GLOSS, 1]: shiny spots
    covering ``spot_fraction`` of each face, the same physical cube in every scenario. Cell (i, j)
    covers the face's first and second tangent coordinates (``FACE_TANGENT_AXES`` order) from -e/2."""
    rng = np.random.default_rng(GLOSS_SEED)
    faces = []
    for _ in range(len(FACE_NORMALS_CUBE)):
        field = cv2.GaussianBlur(rng.standard_normal((GLOSS_GRID, GLOSS_GRID)), (0, 0), GLOSS_SPOT_CELLS)
        shiny_cells = round(spot_fraction * field.size)
        shiny = np.zeros(field.size, dtype=bool)
        shiny[np.argsort(field, axis=None)[field.size - shiny_cells:]] = True
        faces.append(np.where(shiny.reshape(field.shape), 1.0, MATTE_GLOSS))
    gloss = np.stack(faces)
    gloss.setflags(write=False)
    return gloss


def _draw_depth_error(
    scenario: Scenario, intrinsics: Intrinsics, baseline_m: float, key: tuple[int, int, int]
) -> CameraDepthError:
    """One camera's draw of the scenario's depth-error shapes, each from its own random stream."""
    shapes = scenario.depth_error
    seed, row, col = key

    def stream(index: int) -> np.random.Generator:
        return np.random.default_rng([seed, DEPTH_ERROR_STREAM, index, row, col])

    width, height = intrinsics.width, intrinsics.height
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    centre = ((width - 1) / 2, (height - 1) / 2)
    values: dict[str, object] = {
        "focal_baseline_px_m": intrinsics.fx * baseline_m,
        "image_centre_px": centre,
        "image_size_px": (width, height),
    }
    if shapes.disparity_offset_px:
        draw = stream(DISPARITY_STREAM)
        magnitude = shapes.disparity_offset_px * draw.uniform(DISPARITY_MIN_SHARE, 1.0)
        values["disparity_offset_px"] = float(magnitude * draw.choice([-1.0, 1.0]))
    if shapes.tilt_rms:
        angle = stream(TILT_STREAM).uniform(0, 2 * np.pi)
        along = (u - centre[0]) * np.cos(angle) + (v - centre[1]) * np.sin(angle)
        gain = shapes.tilt_rms / np.sqrt(np.mean(along**2))
        values["tilt_per_px"] = (float(gain * np.cos(angle)), float(gain * np.sin(angle)))
    if shapes.ripple_rms:
        draw = stream(RIPPLE_STREAM)
        angle, cycles = draw.uniform(0, 2 * np.pi), draw.uniform(*shapes.ripple_cycles)
        phase = draw.uniform(0, 2 * np.pi)
        extent_px = width * abs(np.cos(angle)) + height * abs(np.sin(angle))  # the image's extent along the ripple
        wavenumber = 2 * np.pi * cycles / extent_px
        wave = np.sin(wavenumber * (np.cos(angle) * u + np.sin(angle) * v) + phase)
        values["ripple_wavevector_rad_per_px"] = (float(wavenumber * np.cos(angle)), float(wavenumber * np.sin(angle)))
        values["ripple_phase_rad"] = float(phase)
        values["ripple_mean"] = float(wave.mean())
        values["ripple_amplitude"] = float(shapes.ripple_rms / wave.std())
    if shapes.bowl_rms:
        draw = stream(BOWL_STREAM)
        offset = shapes.bowl_centre_offset * width * np.sqrt(draw.uniform()) * np.array(_unit_circle(draw))
        bowl_centre = (float(intrinsics.ppx + offset[0]), float(intrinsics.ppy + offset[1]))
        squared = (u - bowl_centre[0]) ** 2 + (v - bowl_centre[1]) ** 2
        values["bowl_centre_px"] = bowl_centre
        values["bowl_mean_px2"] = float(squared.mean())
        values["bowl_per_px2"] = float(draw.choice([-1.0, 1.0]) * shapes.bowl_rms / squared.std())
    if shapes.pattern_rms:
        values["pattern_rms"] = shapes.pattern_rms
        values["pattern_blob_px"] = shapes.pattern_blob_px
        values["pattern_seed"] = int(stream(PATTERN_STREAM).integers(0, 2**31))
    return CameraDepthError(**values)  # type: ignore[arg-type]


def _unit_circle(rng: np.random.Generator) -> tuple[float, float]:
    angle = rng.uniform(0, 2 * np.pi)
    return float(np.cos(angle)), float(np.sin(angle))


def _color_gain(gain_max: float, rng: np.random.Generator) -> tuple[float, float, float]:
    exposure = 1 + rng.uniform(-1, 1) * gain_max
    balance = 1 + rng.uniform(-1, 1, 3) * gain_max * WHITE_BALANCE_SHARE
    return (float(exposure * balance[0]), float(exposure * balance[1]), float(exposure * balance[2]))


def _camera_pose(scenario: Scenario, row: int, col: int, rng: np.random.Generator) -> np.ndarray:
    pillar = pillar_xy(scenario, col)
    inward = -pillar / np.linalg.norm(pillar)
    height_m = scenario.row_heights_m[row - 1]
    position = np.append(pillar + inward * MOUNT_INSET_M, height_m)
    target = np.array([0.0, 0.0, _aim_height(scenario, height_m, float(np.linalg.norm(position[:2])))])
    forward = (target - position) / np.linalg.norm(target - position)
    down = -WORLD_UP + forward * forward[2]  # world down, made orthogonal to the optical axis
    down /= np.linalg.norm(down)
    if scenario.orientation == "portrait":  # image columns run down the world
        nominal = np.column_stack([down, np.cross(forward, down), forward])
    else:  # landscape: image rows run down the world
        nominal = np.column_stack([np.cross(down, forward), down, forward])
    perturbation = scenario.perturbation
    tilt = Rotation.from_rotvec(_random_unit(rng) * np.radians(rng.uniform(0, perturbation.angle_deg)))
    offset = rng.uniform(-perturbation.position_m, perturbation.position_m, 3)
    return make_transform(nominal @ tilt.as_matrix(), position + offset)


def _aim_height(scenario: Scenario, camera_height_m: float, distance_m: float) -> float:
    # Aim half-way (in angle) between the lowest and highest cube extents, so all heights fit.
    half_edge = scenario.cube.edge_m / 2
    low = np.arctan2(min(scenario.cube.heights_m) - half_edge - camera_height_m, distance_m)
    high = np.arctan2(max(scenario.cube.heights_m) + half_edge - camera_height_m, distance_m)
    return float(camera_height_m + distance_m * np.tan((low + high) / 2))


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    vector = rng.normal(size=3)
    return vector / np.linalg.norm(vector)


def _intrinsics(
    width: int,
    height: int,
    hfov_deg: float,
    model: Distortion,
    coeffs: tuple[float, float, float, float, float],
    rng: np.random.Generator,
) -> Intrinsics:
    focal = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return Intrinsics(
        width=width,
        height=height,
        fx=float(focal * (1 + rng.normal(0, FOCAL_JITTER))),
        fy=float(focal * (1 + rng.normal(0, FOCAL_JITTER))),
        ppx=float((width - 1) / 2 + rng.normal(0, PRINCIPAL_JITTER * width)),
        ppy=float((height - 1) / 2 + rng.normal(0, PRINCIPAL_JITTER * width)),
        model=model,
        coeffs=coeffs,
    )


def _color_from_depth(offset_m: float, rng: np.random.Generator) -> np.ndarray:
    rotation = Rotation.from_rotvec(_random_unit(rng) * np.radians(rng.uniform(0, COLOR_ROTATION_MAX_DEG)))
    depth_from_color = make_transform(rotation, [offset_m, 0.0, 0.0])
    return invert_transform(depth_from_color)


def _smooth_error_coeffs(rms: float, rng: np.random.Generator) -> tuple[tuple[float, ...], ...]:
    size = SMOOTH_ERROR_ORDER + 1
    order_sum = np.add.outer(np.arange(size), np.arange(size))
    coeffs = rng.normal(size=(size, size)) / (1 + order_sum)  # favour the lowest frequencies
    coeffs[0, 0] = 0.0  # zero mean: the mean error is the scale bias, kept apart
    # cos(i pi u) over [0, 1] has mean square 1 for i = 0 and 1/2 otherwise, and the terms are orthogonal
    weights = np.where(np.arange(size) == 0, 1.0, 0.5)
    current = np.sqrt(np.sum(coeffs**2 * np.outer(weights, weights)))
    coeffs *= rms / current
    return tuple(tuple(float(c) for c in row) for row in coeffs)


def _build_positions(scenario: Scenario, serials: list[str], rng: np.random.Generator) -> tuple[CubePosition, ...]:
    cube = scenario.cube
    positions = []
    for height_index, height_m in enumerate(cube.heights_m, start=1):
        for capture in range(1, cube.captures_per_height + 1):
            xy = rng.uniform(-cube.xy_jitter_m, cube.xy_jitter_m, 2)
            yaw = np.radians(rng.uniform(-cube.yaw_jitter_deg, cube.yaw_jitter_deg))
            missing = frozenset(s for s in serials if rng.uniform() < scenario.hard.missing_fraction)
            positions.append(
                CubePosition(
                    name=f"h{height_index:02d}-c{capture}",
                    height_index=height_index,
                    capture=capture,
                    height_m=height_m,
                    world_from_cube=make_transform(Rotation.from_euler("z", yaw), [xy[0], xy[1], height_m]),
                    missing_serials=missing,
                )
            )
    return tuple(positions)


# --------------------------------------------------------------------------------------------
# Scene


def _enclosure(scenario: Scenario) -> tuple[Primitive, ...]:
    """The booth's floor, walls and ceiling: one box seen from inside. An open side moves that
    wall ``open_side_distance_m`` out, where the room around the booth ends."""
    low, high = wall_offsets(scenario)
    for side in scenario.walls.open_sides:
        axis, sign = SIDES[side]
        if sign > 0:
            high[axis] += scenario.walls.open_side_distance_m
        else:
            low[axis] -= scenario.walls.open_side_distance_m
    centre = np.append((low + high) / 2, CEILING_HEIGHT_M / 2)
    half = np.append((high - low) / 2, CEILING_HEIGHT_M / 2)
    wall = Material.WALL
    return (
        Box(
            world_from_box=make_transform(np.eye(3), centre),
            half_extents_m=half,
            material=wall,
            inside=True,
            face_materials=(wall, wall, wall, wall, Material.CEILING, Material.FLOOR),
        ),
    )


def wall_offsets(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The booth walls' positions: (x, y) of the -x/-y walls and of the +x/+y walls, metres."""
    half = np.asarray(scenario.booth_size_m) / 2 + WALL_CLEARANCE_M
    return -half, half.copy()


def _scene_variations(scenario: Scenario, rng: np.random.Generator) -> tuple[Primitive, ...]:
    """Curtains, stands and the furniture beyond open sides, each drawn from ``rng`` only when on
    (so a booth without them builds exactly as before they existed)."""
    parts: list[Primitive] = [_curtain(scenario, side, rng) for side in scenario.walls.curtain_sides]
    occlusion = scenario.occlusion
    for _ in range(occlusion.rods):
        distance, angle = rng.uniform(*occlusion.rod_distance_m), rng.uniform(0, 2 * np.pi)
        foot = distance * np.array([np.cos(angle), np.sin(angle), 0.0])
        parts.append(Cylinder(foot, foot + WORLD_UP * STAND_HEIGHT_M, occlusion.rod_radius_m, Material.OCCLUDER))
    for side in scenario.walls.open_sides:
        parts.extend(_furniture(scenario, side, rng))
    return tuple(parts)


def _curtain(scenario: Scenario, side: str, rng: np.random.Generator) -> Curtain:
    walls = scenario.walls
    axis, sign = SIDES[side]
    low, high = wall_offsets(scenario)
    wall_at = high[axis] if sign > 0 else low[axis]
    other = 1 - axis
    inward = np.zeros(3)
    inward[axis] = -sign
    along = np.zeros(3)
    along[other] = 1.0
    origin = np.zeros(3)
    origin[axis] = wall_at - sign * (walls.curtain_gap_m + walls.curtain_fold_depth_m / 2)
    rotation = np.column_stack([inward, along, np.cross(inward, along)])
    if rotation[2, 2] < 0:  # keep z up: flip the along axis
        rotation[:, 1] *= -1
        rotation[:, 2] *= -1
    return Curtain(
        world_from_curtain=make_transform(rotation, origin),
        half_width_m=float(high[other] - low[other]) / 2,
        height_m=walls.curtain_height_m,
        fold_amplitude_m=walls.curtain_fold_depth_m / 2,
        fold_width_m=walls.curtain_fold_width_m,
        phase_rad=float(rng.uniform(0, 2 * np.pi)),
    )


def _furniture(scenario: Scenario, side: str, rng: np.random.Generator) -> list[Primitive]:
    """A desk out in the room beyond an open side and a shelf against its far wall."""
    axis, sign = SIDES[side]
    low, high = wall_offsets(scenario)
    booth_wall = high[axis] if sign > 0 else low[axis]
    distance = scenario.walls.open_side_distance_m
    other = 1 - axis
    parts: list[Primitive] = []
    for half_extents, out_m in (
        (DESK_HALF_M, distance * rng.uniform(0.3, 0.6)),
        (SHELF_HALF_M, distance - SHELF_HALF_M[0] - FURNITURE_GAP_M),
    ):
        centre = np.zeros(3)
        centre[axis] = booth_wall + sign * max(out_m, half_extents[0] + FURNITURE_GAP_M)
        centre[other] = rng.uniform(low[other], high[other]) * FURNITURE_SPREAD
        centre[2] = half_extents[2]
        half = np.empty(3)
        half[axis], half[other], half[2] = half_extents  # (depth away from the booth, width along it, height)
        parts.append(Box(make_transform(np.eye(3), centre), half, Material.FURNITURE))
    return parts


def _place_people(
    scenario: Scenario, positions: tuple[CubePosition, ...], rng: np.random.Generator
) -> tuple[CubePosition, ...]:
    """Each position with a person standing beside the cube, facing it (when the scenario has one)."""
    if not scenario.occlusion.person:
        return positions
    placed = []
    low, high = wall_offsets(scenario)
    for position in positions:
        centre = position.world_from_cube[:2, 3]
        distance, angle = rng.uniform(*scenario.occlusion.person_distance_m), rng.uniform(0, 2 * np.pi)
        spot = np.clip(centre + distance * np.array([np.cos(angle), np.sin(angle)]),
                       low + PERSON_WALL_CLEARANCE_M, high - PERSON_WALL_CLEARANCE_M)
        facing = np.arctan2(*(centre - spot)[::-1])
        placed.append(dataclasses.replace(position, person_pose=(float(spot[0]), float(spot[1]), float(facing))))
    return tuple(placed)


def person(position: CubePosition) -> tuple[Primitive, ...]:
    """The person standing at ``position.person_pose`` (none if nobody does): legs, torso, arms
    and head, about 1.75 m tall, facing the cube."""
    if position.person_pose is None:
        return ()
    x, y, yaw = position.person_pose
    facing = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    side = np.array([-facing[1], facing[0], 0.0])
    foot = np.array([x, y, 0.0])
    parts: list[Primitive] = []
    for lateral, radius, bottom, top, material in PERSON_LIMBS:
        base = foot + side * lateral
        parts.append(Cylinder(base + WORLD_UP * bottom, base + WORLD_UP * top, radius, material))
    torso = make_transform(Rotation.from_euler("z", yaw), foot + WORLD_UP * PERSON_TORSO_CENTRE_M)
    parts.append(Box(torso, PERSON_TORSO_HALF_M, Material.CLOTHES))
    return tuple(parts)


def _pillars(scenario: Scenario) -> tuple[Primitive, ...]:
    half = np.array([PILLAR_HALF_WIDTH_M, PILLAR_HALF_WIDTH_M, PILLAR_HEIGHT_M / 2])
    return tuple(
        Box(make_transform(np.eye(3), np.append(pillar_xy(scenario, col), PILLAR_HEIGHT_M / 2)), half, Material.PILLAR)
        for col in range(1, scenario.cameras_per_row + 1)
    )


def _housings(cameras: tuple[VirtualCamera, ...]) -> tuple[Primitive, ...]:
    depth_from_housing = make_transform(np.eye(3), HOUSING_CENTRE_DEPTH_M)
    return tuple(
        Box(c.world_from_depth @ depth_from_housing, HOUSING_HALF_EXTENTS_M, Material.HOUSING, owner=c.serial)
        for c in cameras
    )


def _clutter(scenario: Scenario, rng: np.random.Generator) -> tuple[Primitive, ...]:
    hard = scenario.hard
    clutter: list[Primitive] = []
    for col in rng.permutation(np.arange(1, scenario.cameras_per_row + 1))[: hard.occluders]:
        pillar = pillar_xy(scenario, int(col))
        across = np.array([-pillar[1], pillar[0]]) / np.linalg.norm(pillar)
        foot = pillar * rng.uniform(*OCCLUDER_ALONG) + across * rng.uniform(-OCCLUDER_ACROSS_M, OCCLUDER_ACROSS_M)
        clutter.append(
            Cylinder(np.append(foot, 0.0), np.append(foot, CEILING_HEIGHT_M), hard.occluder_radius_m, Material.OCCLUDER)
        )
    if hard.distractor:
        clutter.extend(_distractors(scenario, rng))
    return tuple(clutter)


def _distractors(scenario: Scenario, rng: np.random.Generator) -> list[Primitive]:
    # Both stand towards the middle of a wall, away from the diagonals the cameras look along, so
    # they are in view but never behind the cube: a box on the floor and a towel hung low.
    box_side = rng.choice([-1.0, 1.0])
    box_centre = [
        rng.uniform(-DISTRACTOR_BOX_SHIFT_M, DISTRACTOR_BOX_SHIFT_M),
        box_side * DISTRACTOR_BOX_RADIUS_M,
        DISTRACTOR_BOX_HALF_M[2],
    ]
    box_yaw = Rotation.from_euler("z", rng.uniform(-DISTRACTOR_YAW_MAX_DEG, DISTRACTOR_YAW_MAX_DEG), degrees=True)
    wall_side = rng.choice([-1.0, 1.0])
    if ("+x" if wall_side > 0 else "-x") in scenario.walls.open_sides:
        wall_side = -wall_side  # the towel hangs on a wall that is there
    wall_x = wall_side * (scenario.booth_size_m[0] / 2 + WALL_CLEARANCE_M - TOWEL_HALF_M[0] - TOWEL_GAP_M)
    towel_centre = [wall_x, rng.uniform(-TOWEL_SHIFT_M, TOWEL_SHIFT_M), rng.uniform(*TOWEL_HEIGHT_M)]
    return [
        Box(make_transform(box_yaw, box_centre), DISTRACTOR_BOX_HALF_M, Material.DISTRACTOR),
        Box(make_transform(np.eye(3), towel_centre), TOWEL_HALF_M, Material.DISTRACTOR),
    ]


def cube_and_tripod(scenario: Scenario, position: CubePosition) -> tuple[Primitive, ...]:
    """The cube (a ``Material.CUBE`` box) and its tripod at one position."""
    edge, tripod = scenario.cube.edge_m, scenario.tripod
    centre = position.world_from_cube[:3, 3]
    yaw = np.arctan2(position.world_from_cube[1, 0], position.world_from_cube[0, 0])
    floor_under = np.array([centre[0], centre[1], 0.0])
    hub = np.array([centre[0], centre[1], tripod.leg_top_m])
    parts: list[Primitive] = [
        Box(position.world_from_cube, np.full(3, edge / 2), Material.CUBE),
        Cylinder(floor_under, centre - WORLD_UP * edge / 2, tripod.column_radius_m, Material.TRIPOD),
    ]
    if tripod.rod_above_m > 0:
        rod_top = centre + WORLD_UP * (edge / 2 + tripod.rod_above_m)
        parts.append(Cylinder(centre, rod_top, tripod.rod_radius_m, Material.TRIPOD))
    for k in range(3):
        angle = yaw + k * 2 * np.pi / 3
        foot = floor_under + tripod.leg_spread_m * np.array([np.cos(angle), np.sin(angle), 0.0])
        parts.append(Cylinder(hub, foot, tripod.leg_radius_m, Material.TRIPOD))
    return tuple(parts)


@lru_cache(maxsize=1)
def marker_lines() -> np.ndarray:
    """The cube marker's curves: (6 faces, lines, 5) rows of (axis, offset_m, amplitude_m,
    wavenumber_rad_per_m, phase_rad): a line follows ``w = offset + amplitude sin(k s + phase)``
    in the face's 2-D coordinates, where ``axis`` 0 means w is the face's first coordinate."""
    rng = np.random.default_rng(MARKER_SEED)
    shape = (len(FACE_NORMALS_CUBE), MARKER_LINES_PER_FACE)
    return np.stack(
        [
            rng.integers(0, 2, shape).astype(np.float64),
            rng.uniform(-0.08, 0.08, shape),
            rng.uniform(0.01, 0.03, shape),
            rng.uniform(12.0, 30.0, shape),
            rng.uniform(0, 2 * np.pi, shape),
        ],
        axis=-1,
    )

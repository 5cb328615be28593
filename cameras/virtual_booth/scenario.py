"""Virtual-booth scenarios: what the booth looks like and how its cameras misbehave.

A scenario is a TOML (or JSON) file. It is validated with pydantic at the edge (unknown keys are
errors that name the key) and converted, in one place, into the frozen dataclasses below. A file
may start from another scenario with ``base = "standard"`` and override only some fields.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from calibration.camera_model import Distortion
from cameras.errors import ScenarioError

SCENARIO_DIR = Path(__file__).parent / "scenarios"
SCENARIO_SUFFIXES = (".toml", ".json")
PILLARS = 4  # the booth has one pillar per floor corner and one camera per pillar in each row
PERSON_MIN_DISTANCE_M = 0.45  # a person's body reaches 0.15 m from their centre; the tripod's legs 0.35 m
CameraModel = Literal["D415", "D435"]
Orientation = Literal["portrait", "landscape"]
Side = Literal["+x", "-x", "+y", "-y"]  # a wall of the booth, by the world axis its outward normal points along
MAX_BASE_DEPTH = 8  # ``base`` chains longer than this are surely a cycle


# --------------------------------------------------------------------------------------------
# Domain values (inside)


@dataclass(frozen=True, slots=True)
class DepthStream:
    """Depth (z16) stream: image size in pixels, horizontal field of view in the sensor's own
    (landscape) orientation, frame rate, and the size of one depth unit in metres."""

    width: int
    height: int
    hfov_deg: float
    fps: int
    depth_units_m: float


@dataclass(frozen=True, slots=True)
class ColorStream:
    """Colour (rgb8) stream: size, field of view, frame rate, lens distortion (librealsense's
    ``(k1, k2, p1, p2, k3)``) and the colour sensor's offset from the depth origin along +x."""

    width: int
    height: int
    hfov_deg: float
    fps: int
    distortion: Distortion
    coeffs: tuple[float, float, float, float, float]
    offset_m: float


@dataclass(frozen=True, slots=True)
class Noise:
    """Sensor faults.

    ``depth_sigma_at_1m_m``: depth noise std at 1 m (grows with z^2). ``hole_fraction``: share of
    pixels without depth (blobs of about ``hole_blob_px`` pixels plus a little salt noise).
    ``flying_pixel_fraction``: share of depth-discontinuity pixels given an interpolated depth.
    ``smooth_error_rms``: RMS over the image of the fixed multiplicative depth error field.
    ``depth_scale_bias_max``: per-camera scale bias drawn in ``1 +- max``. ``color_sigma``: colour
    noise std in 8-bit levels. ``color_gain_max``: per-camera exposure gain drawn in ``1 +- max``,
    times a per-channel white-balance error a third as large.
    """

    depth_sigma_at_1m_m: float
    hole_fraction: float
    hole_blob_px: float
    flying_pixel_fraction: float
    smooth_error_rms: float
    depth_scale_bias_max: float
    color_sigma: float
    color_gain_max: float


@dataclass(frozen=True, slots=True)
class DepthError:
    """Depth-error shapes beyond the scale bias and the smooth cosine field of ``Noise`` (which is
    the renderer's own shape). Each is a physical fault of a D4xx, drawn per camera from its
    amplitude; all are off (0) by default. Amplitudes of the fields are the RMS over the depth
    image of the relative error (0.001 = 0.1 % of depth, the order of a D4xx's non-flatness);
    each field has zero mean over the image (its mean is the scale bias, kept apart).

    ``disparity_offset_px``: a stereo disparity offset ``d`` per camera, magnitude drawn in
    ``[a/2, a]`` px with a random sign: recorded ``z' = f B / (f B / z + d)`` with ``f`` the
    depth focal length (px) and ``B`` the baseline, so the error grows as ``z^2`` (what the SDK's
    Tare calibration fixes; real units are off by 0.02-0.1 px). ``tilt_rms``: a plane of depth
    factor across the image in a random direction (a tilted imager or a warped baseline).
    ``ripple_rms``: a sinusoid across the image, ``ripple_cycles`` (min, max) cycles over the
    image's extent in a random direction, random phase. ``bowl_rms``: a factor growing with the
    squared distance from a centre up to ``bowl_centre_offset`` x image width from the principal
    point (random sign: bowl or dome; lens/imager curvature). ``pattern_rms``: a fixed
    per-camera pattern, smoothed white noise whose autocorrelation is ``pattern_blob_px`` wide
    at half maximum (blobs that size; the projector pattern and matching artefacts).
    """

    disparity_offset_px: float = 0.0
    tilt_rms: float = 0.0
    ripple_rms: float = 0.0
    ripple_cycles: tuple[float, float] = (2.0, 4.0)
    bowl_rms: float = 0.0
    bowl_centre_offset: float = 0.25
    pattern_rms: float = 0.0
    pattern_blob_px: float = 15.0


@dataclass(frozen=True, slots=True)
class ColorEffects:
    """What a real colour camera and real materials add to the renderer's linear, matte image; all
    off by default.

    ``srgb_gamma``: encode with the sRGB transfer curve (IEC 61966-2-1) before 8-bit quantisation,
    as the camera's ISP does (the renderer is linear without it). ``auto_exposure``: per recording,
    scale the exposure so the median luminance encodes to ``exposure_target`` (0..1; 0.5 matches
    the real D435 recording), then clip at the sensor's full well. ``white_balance_mired``: each
    camera's auto white balance misjudges the booth light (``light_cct_k``, kelvin) by a draw in
    +- this many mired (1e6 / K), giving per-channel gains from the Planckian locus (a warm or
    cool cast on grey). ``specular_strength``: the cube's paint is matte with shiny spots
    (``gloss_spot_fraction`` of its surface; the rest a tenth as glossy): Blinn-Phong highlights
    (exponent ``specular_exponent``) of the ceiling lamp and of an LED strip on every pillar, white,
    added to the linear radiance (strength 1: a spot facing the lamp's mirror direction gets the
    lamp's full diffuse irradiance on top). ``cube_albedo``: the cube's linear RGB reflectance
    instead of the renderer's (0.18, 0.62, 0.22).
    """

    srgb_gamma: bool = False
    auto_exposure: bool = False
    exposure_target: float = 0.5
    white_balance_mired: float = 0.0
    light_cct_k: float = 4000.0
    specular_strength: float = 0.0
    specular_exponent: float = 150.0
    gloss_spot_fraction: float = 0.25
    cube_albedo: tuple[float, float, float] | None = None

    @property
    def any(self) -> bool:
        """Whether any effect is on (off: the renderer's linear image, as before they existed)."""
        return bool(self.srgb_gamma or self.auto_exposure or self.white_balance_mired or self.specular_strength
                    or self.cube_albedo is not None)


@dataclass(frozen=True, slots=True)
class Occlusion:
    """What stands between cameras and the cube besides its tripod; all off by default.

    ``person``: someone (the operator) stands beside the cube at every position, ``person_distance_m``
    (min, max) from its centre in a random direction (drawn per position), so the cameras behind
    them lose part or all of the cube. ``rods``: vertical stands (a light or microphone stand) of
    ``rod_radius_m`` fixed in the booth ``rod_distance_m`` (min, max) from its axis, cutting a
    slice out of the cube in the views they cross.
    """

    person: bool = False
    person_distance_m: tuple[float, float] = (0.5, 0.65)
    rods: int = 0
    rod_radius_m: float = 0.015
    rod_distance_m: tuple[float, float] = (0.25, 0.4)


@dataclass(frozen=True, slots=True)
class Walls:
    """Which booth walls are not the flat default; sides named by their outward axis ("+x", ...).

    ``curtain_sides``: a curtain hangs ``curtain_gap_m`` in front of that wall, from the floor to
    ``curtain_height_m``, with vertical folds: ``curtain_fold_depth_m`` peak to peak, one fold per
    ``curtain_fold_width_m`` (not a plane). ``open_sides``: no wall there; the room goes on for
    ``open_side_distance_m`` beyond it, to a far wall, with furniture in between (far, cluttered
    background).
    """

    curtain_sides: tuple[Side, ...] = ()
    curtain_fold_depth_m: float = 0.05
    curtain_fold_width_m: float = 0.2
    curtain_gap_m: float = 0.06
    curtain_height_m: float = 2.2
    open_sides: tuple[Side, ...] = ()
    open_side_distance_m: float = 3.0


@dataclass(frozen=True, slots=True)
class Perturbation:
    """How far each camera's mount is off its nominal pose: up to ``position_m`` per axis and a
    rotation of up to ``angle_deg`` about a random axis."""

    position_m: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class Cube:
    """The calibration cube's placements: edge length, centre heights above the floor (one per
    height index), captures per height, and the random xy offset and yaw of each capture."""

    edge_m: float
    heights_m: tuple[float, ...]
    captures_per_height: int
    xy_jitter_m: float
    yaw_jitter_deg: float


@dataclass(frozen=True, slots=True)
class Tripod:
    """The tripod holding the cube: a column under the cube, a thin rod sticking out of its top
    face, and three legs from ``leg_top_m`` above the floor to ``leg_spread_m`` from the column."""

    column_radius_m: float
    rod_radius_m: float
    rod_above_m: float
    leg_radius_m: float
    leg_top_m: float
    leg_spread_m: float


@dataclass(frozen=True, slots=True)
class HardExtras:
    """Hard-mode clutter: ``occluders`` thin vertical rods between the cube and some pillars, a
    green ``distractor`` (a box on the floor and a towel on a wall), and the share of
    (camera, position) pairs that were not recorded."""

    occluders: int
    occluder_radius_m: float
    distractor: bool
    missing_fraction: float


@dataclass(frozen=True, slots=True)
class Scenario:
    """A complete virtual booth: layout, streams, faults and cube protocol. Metres and degrees.

    ``row_heights_m`` gives the camera height of each row, top row first; ``booth_size_m`` is the
    (x, y) floor size between the pillars' centres. ``camera_model`` sets the device name, serial
    prefix and stereo baseline (D415 55 mm, D435 50 mm); the streams' sizes and fields of view are
    set in ``depth`` and ``color``. ``orientation``: cameras mounted in portrait (image columns run
    down the world) or landscape (image rows run down).
    """

    name: str
    description: str
    camera_model: CameraModel
    orientation: Orientation
    rows: int
    cameras_per_row: int
    row_heights_m: tuple[float, ...]
    booth_size_m: tuple[float, float]
    frames_per_position: int
    depth: DepthStream
    color: ColorStream
    noise: Noise
    perturbation: Perturbation
    cube: Cube
    tripod: Tripod
    hard: HardExtras
    depth_error: DepthError = DepthError()
    color_effects: ColorEffects = ColorEffects()
    occlusion: Occlusion = Occlusion()
    walls: Walls = Walls()

    @property
    def positions_count(self) -> int:
        """Number of cube positions (heights x captures per height)."""
        return len(self.cube.heights_m) * self.cube.captures_per_height


# --------------------------------------------------------------------------------------------
# Schema (edge)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # TOML allows nan and inf


class _DepthModel(_Strict):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    hfov_deg: float = Field(gt=0, lt=180)
    fps: int = Field(gt=0)
    depth_units_m: float = Field(default=0.001, gt=0)


class _ColorModel(_Strict):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    hfov_deg: float = Field(gt=0, lt=180)
    fps: int = Field(gt=0)
    distortion: Literal["brown_conrady", "none"] = "brown_conrady"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    offset_m: float = Field(default=0.015, ge=0, lt=0.2)

    @field_validator("coeffs")
    @classmethod
    def _small(cls, coeffs: tuple[float, ...]) -> tuple[float, ...]:
        # the renderer's culling margin and librealsense's iterative inversion assume mild lenses
        if max(abs(c) for c in coeffs) > 0.2:
            raise ValueError("each coefficient must be within +-0.2")
        return coeffs


class _NoiseModel(_Strict):
    depth_sigma_at_1m_m: float = Field(ge=0, lt=0.05)
    hole_fraction: float = Field(ge=0, lt=0.5)
    hole_blob_px: float = Field(gt=0)
    flying_pixel_fraction: float = Field(ge=0, le=1)
    smooth_error_rms: float = Field(ge=0, lt=0.05)
    depth_scale_bias_max: float = Field(ge=0, lt=0.1)
    color_sigma: float = Field(ge=0, lt=50)
    color_gain_max: float = Field(ge=0, lt=0.5)


class _DepthErrorModel(_Strict):
    disparity_offset_px: float = Field(default=0.0, ge=0, le=1)
    tilt_rms: float = Field(default=0.0, ge=0, lt=0.05)
    ripple_rms: float = Field(default=0.0, ge=0, lt=0.05)
    ripple_cycles: tuple[float, float] = (2.0, 4.0)
    bowl_rms: float = Field(default=0.0, ge=0, lt=0.05)
    bowl_centre_offset: float = Field(default=0.25, ge=0, le=0.5)
    pattern_rms: float = Field(default=0.0, ge=0, lt=0.05)
    pattern_blob_px: float = Field(default=15.0, ge=2, le=200)

    @field_validator("ripple_cycles")
    @classmethod
    def _cycles(cls, cycles: tuple[float, float]) -> tuple[float, float]:
        if not 0 < cycles[0] <= cycles[1] <= 50:
            raise ValueError("must be (min, max) with 0 < min <= max <= 50")
        return cycles


class _ColorEffectsModel(_Strict):
    srgb_gamma: bool = False
    auto_exposure: bool = False
    exposure_target: float = Field(default=0.5, gt=0, lt=1)
    white_balance_mired: float = Field(default=0.0, ge=0, le=200)
    light_cct_k: float = Field(default=4000.0, ge=2000, le=10000)
    specular_strength: float = Field(default=0.0, ge=0, le=10)
    specular_exponent: float = Field(default=150.0, ge=1, le=10000)
    gloss_spot_fraction: float = Field(default=0.25, ge=0, le=1)
    cube_albedo: tuple[float, float, float] | None = None

    @field_validator("cube_albedo")
    @classmethod
    def _reflectance(cls, albedo: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if albedo is not None and not all(0 <= a <= 1 for a in albedo):
            raise ValueError("each channel must be a reflectance in 0..1")
        return albedo


def _range(values: tuple[float, float]) -> tuple[float, float]:
    if not 0 <= values[0] <= values[1]:
        raise ValueError("must be (min, max) with 0 <= min <= max")
    return values


class _OcclusionModel(_Strict):
    person: bool = False
    person_distance_m: tuple[float, float] = (0.5, 0.65)
    rods: int = Field(default=0, ge=0, le=8)
    rod_radius_m: float = Field(default=0.015, gt=0, lt=0.1)
    rod_distance_m: tuple[float, float] = (0.25, 0.4)

    @field_validator("person_distance_m")
    @classmethod
    def _beside(cls, values: tuple[float, float]) -> tuple[float, float]:
        values = _range(values)
        if values[0] < PERSON_MIN_DISTANCE_M:
            raise ValueError(f"min must be >= {PERSON_MIN_DISTANCE_M} m (clear of the cube and the tripod's legs)")
        return values

    @field_validator("rod_distance_m")
    @classmethod
    def _rods(cls, values: tuple[float, float]) -> tuple[float, float]:
        return _range(values)


class _WallsModel(_Strict):
    curtain_sides: tuple[Side, ...] = ()
    curtain_fold_depth_m: float = Field(default=0.05, gt=0, le=0.3)
    curtain_fold_width_m: float = Field(default=0.2, gt=0.02, le=2)
    curtain_gap_m: float = Field(default=0.06, ge=0, le=0.3)
    curtain_height_m: float = Field(default=2.2, gt=0.5, le=2.4)
    open_sides: tuple[Side, ...] = ()
    open_side_distance_m: float = Field(default=3.0, ge=0.5, le=20)

    @field_validator("curtain_sides", "open_sides")
    @classmethod
    def _distinct(cls, sides: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(sides)) != len(sides):
            raise ValueError("names a side twice")
        return sides


class _PerturbationModel(_Strict):
    position_m: float = Field(ge=0, lt=0.2)
    angle_deg: float = Field(ge=0, lt=15)


class _CubeModel(_Strict):
    edge_m: float = Field(gt=0, lt=1)
    heights_m: tuple[float, ...] = Field(min_length=1)
    captures_per_height: int = Field(gt=0, lt=100)
    xy_jitter_m: float = Field(ge=0, lt=0.3)
    yaw_jitter_deg: float = Field(ge=0, le=45)

    @field_validator("heights_m")
    @classmethod
    def _positive(cls, heights: tuple[float, ...]) -> tuple[float, ...]:
        if min(heights) <= 0:
            raise ValueError("every height must be > 0")
        return heights


class _TripodModel(_Strict):
    column_radius_m: float = Field(gt=0, lt=0.1)
    rod_radius_m: float = Field(gt=0, lt=0.1)
    rod_above_m: float = Field(ge=0, lt=1)
    leg_radius_m: float = Field(gt=0, lt=0.1)
    leg_top_m: float = Field(gt=0, lt=1)
    leg_spread_m: float = Field(gt=0, lt=0.7)


class _HardModel(_Strict):
    occluders: int = Field(default=0, ge=0, le=PILLARS)
    occluder_radius_m: float = Field(default=0.01, gt=0, lt=0.1)
    distractor: bool = False
    missing_fraction: float = Field(default=0.0, ge=0, lt=0.5)


class _ScenarioModel(_Strict):
    name: str = Field(min_length=1)
    description: str = ""
    camera_model: CameraModel = "D415"
    orientation: Orientation = "portrait"
    rows: int = Field(gt=0, lt=10)
    cameras_per_row: int
    row_heights_m: tuple[float, ...]
    booth_size_m: tuple[float, float]
    frames_per_position: int = Field(gt=0, lt=100)
    depth: _DepthModel
    color: _ColorModel
    noise: _NoiseModel
    perturbation: _PerturbationModel
    cube: _CubeModel
    tripod: _TripodModel
    hard: _HardModel = _HardModel()
    depth_error: _DepthErrorModel = _DepthErrorModel()
    color_effects: _ColorEffectsModel = _ColorEffectsModel()
    occlusion: _OcclusionModel = _OcclusionModel()
    walls: _WallsModel = _WallsModel()

    @field_validator("cameras_per_row")
    @classmethod
    def _one_per_pillar(cls, count: int) -> int:
        if count != PILLARS:
            raise ValueError(f"must be {PILLARS} (one camera per pillar)")
        return count

    @field_validator("row_heights_m")
    @classmethod
    def _one_per_row(cls, heights: tuple[float, ...], info: Any) -> tuple[float, ...]:
        rows = info.data.get("rows")
        if rows is not None and len(heights) != rows:
            raise ValueError(f"must give one height per row ({rows} rows, {len(heights)} heights)")
        if list(heights) != sorted(heights, reverse=True) or min(heights) <= 0:
            raise ValueError("must be > 0 and listed top row first (decreasing)")
        return heights

    @field_validator("booth_size_m")
    @classmethod
    def _floor(cls, size: tuple[float, float]) -> tuple[float, float]:
        if min(size) <= 0.5:
            raise ValueError("both sides must be > 0.5 m")
        return size


# --------------------------------------------------------------------------------------------
# Loading


def available_scenarios() -> tuple[str, ...]:
    """Names of the scenarios bundled with the package, sorted."""
    return tuple(sorted(path.stem for path in SCENARIO_DIR.glob("*.toml")))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a bundled scenario by name ("standard", "quick", "hard") or a .toml/.json file.

    Raises ``ScenarioError`` for an unknown name (listing the available ones), an unreadable file,
    or an invalid or unknown field (named, e.g. ``field 'depth.width': must be > 0``).
    """
    path = _resolve(name_or_path)
    raw = _read_with_base(path, depth=0)
    raw.setdefault("name", path.stem)
    try:
        model = _ScenarioModel.model_validate(raw)
    except ValidationError as error:
        raise ScenarioError(f"scenario {path.name}: {_describe(error)}") from error
    return _to_scenario(model)


def _resolve(name_or_path: str | Path) -> Path:
    candidate = Path(name_or_path)
    if candidate.suffix in SCENARIO_SUFFIXES or candidate.parent != Path("."):
        if not candidate.is_file():
            raise ScenarioError(f"scenario file {candidate} does not exist")
        return candidate
    bundled = SCENARIO_DIR / f"{candidate.name}.toml"
    if not bundled.is_file():
        raise ScenarioError(f"unknown scenario {str(name_or_path)!r}; available: {', '.join(available_scenarios())}")
    return bundled


def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except RecursionError as error:  # both parsers recurse once per level of nesting
        raise ScenarioError(f"scenario {path.name}: cannot read: nested too deeply") from error
    # ValueError: not UTF-8, not TOML or JSON, an integer of more than 4,300 digits
    except (OSError, ValueError) as error:
        raise ScenarioError(f"scenario {path.name}: cannot read: {error}") from error
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {path.name}: top level must be a table")
    return data


def _read_with_base(path: Path, depth: int) -> dict[str, Any]:
    data = _read(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ScenarioError(f"scenario {path.name}: field 'base': must be a scenario name or path")
    if depth >= MAX_BASE_DEPTH:
        raise ScenarioError(f"scenario {path.name}: field 'base': chain is too long (a cycle?)")
    reference = Path(base)
    is_file = reference.suffix in SCENARIO_SUFFIXES or reference.parent != Path(".")
    try:
        base_path = _resolve(path.parent / reference if is_file else base)  # a path is relative to this file
    except ScenarioError as error:
        raise ScenarioError(f"scenario {path.name}: field 'base': {error}") from error
    merged = _read_with_base(base_path, depth + 1)
    merged.pop("name", None)  # the derived scenario is named after itself, not its base
    return _merge(merged, data)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _describe(error: ValidationError) -> str:
    first = error.errors()[0]
    location = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"]).lstrip(".")
    return f"field '{location}': {_message(first)}"


def _message(detail: Any) -> str:
    context = detail.get("ctx", {})
    messages = {
        "extra_forbidden": "unknown field",
        "missing": "is required",
        "greater_than": f"must be > {context.get('gt')}",
        "greater_than_equal": f"must be >= {context.get('ge')}",
        "less_than": f"must be < {context.get('lt')}",
        "less_than_equal": f"must be <= {context.get('le')}",
    }
    if detail["type"] in messages:
        return messages[detail["type"]]
    return str(detail["msg"]).removeprefix("Value error, ")


def _to_scenario(model: _ScenarioModel) -> Scenario:
    color = model.color
    return Scenario(
        name=model.name,
        description=model.description,
        camera_model=model.camera_model,
        orientation=model.orientation,
        rows=model.rows,
        cameras_per_row=model.cameras_per_row,
        row_heights_m=tuple(model.row_heights_m),
        booth_size_m=(model.booth_size_m[0], model.booth_size_m[1]),
        frames_per_position=model.frames_per_position,
        depth=DepthStream(**model.depth.model_dump()),
        color=ColorStream(
            width=color.width,
            height=color.height,
            hfov_deg=color.hfov_deg,
            fps=color.fps,
            distortion=Distortion(color.distortion),
            coeffs=color.coeffs,
            offset_m=color.offset_m,
        ),
        noise=Noise(**model.noise.model_dump()),
        perturbation=Perturbation(**model.perturbation.model_dump()),
        cube=Cube(**model.cube.model_dump()),
        tripod=Tripod(**model.tripod.model_dump()),
        hard=HardExtras(**model.hard.model_dump()),
        depth_error=DepthError(**model.depth_error.model_dump()),
        color_effects=ColorEffects(**model.color_effects.model_dump()),
        occlusion=Occlusion(**model.occlusion.model_dump()),
        walls=Walls(**model.walls.model_dump()),
    )

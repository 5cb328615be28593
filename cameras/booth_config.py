"""``booth.toml``: which cameras form the booth, row by row, and per-booth settings (DESIGN.md section 3).

The optional ``[hosts]`` table names the PC that serves each camera over DDS (``booth camera-host``),
``name = [serial, ...]``: for reporting only (which machine to look at when its cameras go), since
DDS discovery finds the cameras without any list. A camera not named there is on the service's own
PC (USB) or served by a host that announces its own name.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from calibration.observation import CUBE_EDGE_M
from cameras.errors import BoothConfigError

BOOTH_FILE = "booth.toml"
MIN_DEPTH_SCALE_FACTOR = 0.5  # a factor outside [0.5, 2] is a typo, not a camera's scale error
MAX_DEPTH_SCALE_FACTOR = 2.0
HOST_NAME = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9._-]{0,62})$")  # a hostname or a label like "pillar-2"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # TOML allows nan and inf


class _CubeModel(_Strict):
    edge_m: float = Field(CUBE_EDGE_M, gt=0.05, lt=2.0)


class _RowModel(_Strict):
    cameras: list[str] = Field(min_length=1)


class _BoothModel(_Strict):
    reference: str | None = None
    cube: _CubeModel = _CubeModel()
    rows: list[_RowModel] = Field(min_length=1)
    depth_scale: dict[str, float] = {}
    segmentation: dict[str, float | list[float]] = {}
    capture: dict[str, int | float | str | bool] = {}
    hosts: dict[str, list[str]] = {}

    @field_validator("hosts")
    @classmethod
    def _plausible_hosts(cls, hosts: dict[str, list[str]]) -> dict[str, list[str]]:
        for name, cameras in hosts.items():
            if not HOST_NAME.match(name):
                raise ValueError(f"host name {name!r} is not a host name (letters, digits, '.', '-', '_'; "
                                 "at most 63 characters)")
            if not cameras:
                raise ValueError(f"host {name} serves no camera")
        return hosts

    @field_validator("depth_scale")
    @classmethod
    def _plausible_scales(cls, scales: dict[str, float]) -> dict[str, float]:
        for serial, factor in scales.items():
            if not MIN_DEPTH_SCALE_FACTOR <= factor <= MAX_DEPTH_SCALE_FACTOR:
                raise ValueError(f"factor {factor} for camera {serial} is outside [0.5, 2]")
        return scales

    @model_validator(mode="after")
    def _consistent_serials(self) -> _BoothModel:
        serials = [serial for row in self.rows for serial in row.cameras]
        duplicates = sorted({s for s in serials if serials.count(s) > 1})
        if duplicates:
            raise ValueError(f"camera {duplicates[0]} appears in more than one place in rows")
        if self.reference is not None and self.reference not in serials:
            raise ValueError(f"reference camera {self.reference} is not in any row")
        unknown = sorted(set(self.depth_scale) - set(serials))
        if unknown:
            raise ValueError(f"depth_scale names camera {unknown[0]}, which is not in any row")
        served: dict[str, str] = {}
        for host, cameras in self.hosts.items():
            for serial in cameras:
                if serial not in serials:
                    raise ValueError(f"hosts.{host} names camera {serial}, which is not in any row")
                if serial in served:
                    raise ValueError(f"camera {serial} is served by two hosts ({served[serial]} and {host})")
                served[serial] = host
        return self


@dataclass(frozen=True, slots=True)
class BoothConfig:
    """The booth's cameras by row (top row first), the reference camera and per-booth settings."""

    rows: tuple[tuple[str, ...], ...]
    reference: str
    cube_edge_m: float = CUBE_EDGE_M
    depth_scale: dict[str, float] = field(default_factory=dict)
    segmentation: dict[str, float | list[float]] = field(default_factory=dict)
    capture: dict[str, int | float | str | bool] = field(default_factory=dict)
    hosts: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def serials(self) -> tuple[str, ...]:
        return tuple(serial for row in self.rows for serial in row)

    def position_of(self, serial: str) -> tuple[int, int]:
        """(row, column) of a camera, both counted from 1; row 1 is the top row."""
        for row_index, row in enumerate(self.rows, start=1):
            if serial in row:
                return row_index, row.index(serial) + 1
        raise BoothConfigError(f"camera {serial} is not in booth.toml")

    def host_of(self, serial: str) -> str | None:
        """The PC ``[hosts]`` says serves ``serial`` over DDS, or None when it names none."""
        return next((host for host, cameras in self.hosts.items() if serial in cameras), None)


# pydantic tags a union's errors with the member it tried (``("segmentation", "hue_min", "float")``):
# a tag is no key, so messages leave it out and say instead what the field accepts.
UNION_MEMBERS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
                 "list[float]": "a list of numbers"}


def _key_path(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """The keys of an error location, up to the first union member tag."""
    for index, part in enumerate(loc):
        if part in UNION_MEMBERS:
            return loc[:index]
    return loc


def _describe(errors: list[dict[str, Any]]) -> str:
    """``key.path: what is wrong`` for the first validation error. Where a union refused a value,
    the member whose complaint is more than a type mismatch speaks (``nan``: "a finite number");
    when every member only disliked the type, the message says what each would take (the first
    member's complaint alone would mislead: a list is fine where a number is asked)."""
    first = errors[0]
    keys = _key_path(tuple(first["loc"]))
    if first["type"] == "extra_forbidden":
        return f"{_dotted(keys)}: unknown key"
    tried = [error for error in errors if len(error["loc"]) > len(keys) and tuple(error["loc"][: len(keys)]) == keys
             and error["loc"][len(keys)] in UNION_MEMBERS]
    members = list(dict.fromkeys(error["loc"][len(keys)] for error in tried))
    if len(members) < 2:
        return f"{_dotted(keys)}: {first['msg']}"
    specific = [error for error in tried if not error["type"].endswith("_type")]
    if specific:
        where = keys + tuple(part for part in specific[0]["loc"][len(keys) + 1 :] if part not in UNION_MEMBERS)
        return f"{_dotted(where)}: {specific[0]['msg']}"
    return f"{_dotted(keys)}: must be {' or '.join(UNION_MEMBERS[member] for member in members)}"


def _dotted(keys: tuple[Any, ...]) -> str:
    return ".".join(str(part) for part in keys) or BOOTH_FILE


def parse_booth_config(data: dict[str, Any], source: str = BOOTH_FILE) -> BoothConfig:
    """Validate a parsed booth.toml; errors name the file and the offending key."""
    try:
        model = _BoothModel.model_validate(data)
    except ValidationError as error:
        raise BoothConfigError(f"{source}: {_describe(error.errors())}") from error
    rows = tuple(tuple(row.cameras) for row in model.rows)
    return BoothConfig(
        rows=rows,
        reference=model.reference or rows[0][0],
        cube_edge_m=model.cube.edge_m,
        depth_scale=dict(model.depth_scale),
        segmentation=dict(model.segmentation),
        capture=dict(model.capture),
        hosts={host: tuple(cameras) for host, cameras in model.hosts.items()},
    )


def load_booth_config(path: Path) -> BoothConfig:
    """Read and validate ``booth.toml`` at ``path``."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise BoothConfigError(f"{path}: not found") from error
    except OSError as error:
        raise BoothConfigError(f"{path}: cannot be read: {error}") from error
    except RecursionError as error:  # tomllib recurses once per level of nested arrays or tables
        raise BoothConfigError(f"{path}: not valid TOML: nested too deeply") from error
    except ValueError as error:  # TOMLDecodeError, UnicodeDecodeError, an integer of more than 4,300 digits
        raise BoothConfigError(f"{path}: not valid TOML: {error}") from error
    return parse_booth_config(data, str(path))


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def booth_config_to_toml(config: BoothConfig) -> str:
    """Render ``config`` as booth.toml text that ``load_booth_config`` reads back unchanged."""
    lines = [f"reference = {_toml_value(config.reference)}", "", "[cube]", f"edge_m = {config.cube_edge_m!r}"]
    for row in config.rows:
        lines += ["", "[[rows]]", f"cameras = {_toml_value(list(row))}"]
    for table, values in (
        ("depth_scale", config.depth_scale),
        ("segmentation", config.segmentation),
        ("capture", config.capture),
        ("hosts", {host: list(cameras) for host, cameras in config.hosts.items()}),
    ):
        if values:
            lines += ["", f"[{table}]"] + [f"{_toml_value(key)} = {_toml_value(v)}" for key, v in values.items()]
    return "\n".join(lines) + "\n"

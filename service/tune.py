"""``booth tune``: the paper's hyperparameter search (its Table 2) over named parameters.

A grid file names parameters by section (``segmentation``, ``cloud``, ``faces``, ``cube``,
``graph``) with a list of values each; every combination is scored by the MAE of the Table 1
metrics. Feature extraction runs once per combination of feature parameters (on both cores) and
the cheap graph solve once per combination of everything.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from calibration.features import FeatureParams
from calibration.graph_calibration import GraphParams, calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.observation import CubeObservation, RejectedObservation
from calibration.result import CalibrationResult
from cameras.errors import CameraError
from cameras.recording_set import GROUND_TRUTH_FILE, load_ground_truth, open_recording_set
from service.pipeline import extract_observations, segmentation_params

FEATURE_SECTIONS = ("segmentation", "cloud", "faces", "cube")
SECTIONS = (*FEATURE_SECTIONS, "graph")
UNCALIBRATED_PENALTY = 1000.0  # a setting that loses a camera ranks below every one that keeps them all


class GridError(CameraError):
    """Raised when a grid file is unreadable or names an unknown section, parameter or value."""


@dataclass(frozen=True, slots=True)
class TuneRow:
    """One grid point: its settings, how many cameras it calibrated, its Table 1 MAE and truth error."""

    settings: dict[str, Any]
    calibrated: int
    position_mae_mm: float | None
    angle_mae_deg: float | None
    loss: float
    truth_max_deg: float | None
    truth_max_mm: float | None


def _section_defaults(section: str) -> Any:
    features = FeatureParams()
    return GraphParams() if section == "graph" else getattr(features, section)


def load_grid(path: Path) -> dict[str, list[Any]]:
    """Read a grid file into ``{"faces.max_normal_deviation_deg": [15, 20, 25], ...}``, validated."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise GridError(f"{path}: cannot be read as TOML: {error}") from error
    grid: dict[str, list[Any]] = {}
    for section, parameters in data.items():
        if section not in SECTIONS or not isinstance(parameters, dict):
            raise GridError(f"{path}: [{section}]: unknown section (known: {', '.join(SECTIONS)})")
        known = {f.name for f in fields(_section_defaults(section))}
        for name, values in parameters.items():
            if name not in known:
                raise GridError(f"{path}: {section}.{name}: unknown parameter (known: {', '.join(sorted(known))})")
            values = values if isinstance(values, list) else [values]
            if not values:
                raise GridError(f"{path}: {section}.{name}: needs at least one value")
            grid[f"{section}.{name}"] = values
    if not grid:
        raise GridError(f"{path}: names no parameter")
    return grid


def _apply(base: Any, section: str, settings: dict[str, Any]) -> Any:
    own = {key.split(".", 1)[1]: value for key, value in settings.items() if key.startswith(section + ".")}
    return replace(base, **own) if own else base


def _feature_params(settings: dict[str, Any], segmentation: Any) -> FeatureParams:
    base = FeatureParams(segmentation=segmentation)
    return replace(base, **{s: _apply(getattr(base, s), s, settings) for s in FEATURE_SECTIONS})


def _combinations(grid: dict[str, list[Any]], keys: list[str]) -> list[dict[str, Any]]:
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*(grid[k] for k in keys))]


def _mean(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return sum(present) / len(present) if present else None


def _score(result: CalibrationResult, settings: dict[str, Any], booth_size: int, truth: Any) -> TuneRow:
    groups = [*result.metrics.rows, *result.metrics.row_pairs, result.metrics.total]
    position = _mean([g.position_error_mm for g in groups])
    angle = _mean([g.angle_error_deg for g in groups])
    loss = (position or 0.0) + (angle or 0.0) + UNCALIBRATED_PENALTY * (booth_size - len(result.cameras))
    truth_deg = truth_mm = None
    if truth is not None and result.cameras:
        errors = ground_truth_errors(result.transforms, truth.T_reference_from_camera, result.reference_camera)
        truth_deg, truth_mm = errors.max_rotation_deg, errors.max_translation_mm
    return TuneRow(settings, len(result.cameras), position, angle, loss, truth_deg, truth_mm)


def tune(recordings: Path, grid: dict[str, list[Any]], workers: int = 2) -> list[TuneRow]:
    """Score every combination of ``grid`` on the recording set; best (lowest loss) first."""
    recording_set = open_recording_set(recordings)
    booth = recording_set.booth
    truth = load_ground_truth(recordings) if (Path(recordings) / GROUND_TRUTH_FILE).is_file() else None
    feature_keys = [k for k in grid if k.split(".")[0] in FEATURE_SECTIONS]
    graph_keys = [k for k in grid if k.startswith("graph.")]
    rows = []
    for feature_settings in _combinations(grid, feature_keys):
        params = _feature_params(feature_settings, segmentation_params(booth))
        outcomes = extract_observations(recording_set, params, workers)
        observations = [o.result for o in outcomes if isinstance(o.result, CubeObservation)]
        rejected = [o.result for o in outcomes if isinstance(o.result, RejectedObservation)]
        for graph_settings in _combinations(grid, graph_keys):
            graph = _apply(GraphParams(), "graph", graph_settings)
            result = calibrate_paper(observations, booth.rows, booth.reference, booth.depth_scale, graph, rejected)
            rows.append(_score(result, {**feature_settings, **graph_settings}, len(booth.serials), truth))
    return sorted(rows, key=lambda row: row.loss)


def format_table(rows: list[TuneRow]) -> str:
    """The sorted results as a plain-text table."""
    keys = list(rows[0].settings) if rows else []
    has_truth = any(row.truth_max_deg is not None for row in rows)
    header = ["rank", *keys, "cameras", "MAE mm", "MAE deg", "loss"] + (
        ["truth max deg", "truth max mm"] if has_truth else []
    )
    lines = [header]
    for rank, row in enumerate(rows, start=1):
        cells = [
            str(rank),
            *(str(row.settings[k]) for k in keys),
            str(row.calibrated),
            _cell(row.position_mae_mm, 2),
            _cell(row.angle_mae_deg, 3),
            f"{row.loss:.3f}",
        ]
        if has_truth:
            cells += [_cell(row.truth_max_deg, 3), _cell(row.truth_max_mm, 2)]
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(cell.rjust(width) for cell, width in zip(line, widths, strict=True)) for line in lines)


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"

"""A recording set on disk: ``booth.toml`` plus ``<position>/<serial>.bag|.db3`` (DESIGN.md section 3)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.transforms import check_transform
from cameras.booth_config import BOOTH_FILE, BoothConfig, load_booth_config
from cameras.errors import RecordingError
from cameras.playback import RECORDING_SUFFIXES

GROUND_TRUTH_FILE = "ground_truth.json"


@dataclass(frozen=True, slots=True)
class RecordingSet:
    """The files of a recording set: for each position (sorted), the recording of each camera that saw it."""

    root: Path
    booth: BoothConfig
    positions: dict[str, dict[str, Path]]

    @property
    def recording_count(self) -> int:
        return sum(len(files) for files in self.positions.values())


def _position_files(folder: Path, booth: BoothConfig) -> dict[str, Path]:
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix not in RECORDING_SUFFIXES:
            continue
        serial = path.stem
        if serial not in booth.serials:
            raise RecordingError(f"{path}: camera {serial} is not in {BOOTH_FILE}")
        if serial in files:
            raise RecordingError(f"{folder}: camera {serial} has both {files[serial].name} and {path.name}")
        files[serial] = path
    return files


def open_recording_set(root: Path) -> RecordingSet:
    """List a recording set's positions and files; errors name the folder or file at fault."""
    root = Path(root)
    if not root.is_dir():
        raise RecordingError(f"{root}: not a folder")
    booth = load_booth_config(root / BOOTH_FILE)
    positions = {}
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        files = _position_files(folder, booth)
        if files:
            positions[folder.name] = files
    if not positions:
        raise RecordingError(f"{root}: no position folders with .bag or .db3 recordings")
    return RecordingSet(root=root, booth=booth, positions=positions)


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """A virtual-booth set's exact answer: each camera's pose in the reference camera's frame."""

    reference_camera: str
    T_reference_from_camera: dict[str, np.ndarray]
    extra: dict[str, object]


def load_ground_truth(root: Path) -> GroundTruth:
    """Read ``ground_truth.json`` of a recording set; errors name the file and field."""
    path = Path(root) / GROUND_TRUTH_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        with np.errstate(over="ignore", invalid="ignore"):  # a huge entry overflows the rotation check: refused
            transforms = {
                serial: check_transform(matrix, f"{path}: T_reference_from_camera[{serial}]")
                for serial, matrix in data["T_reference_from_camera"].items()
            }
        reference = str(data["reference_camera"])
    except FileNotFoundError as error:
        raise RecordingError(f"{path}: not found (only virtual-booth sets have ground truth)") from error
    except OSError as error:
        raise RecordingError(f"{path}: cannot be read: {error}") from error
    except RecursionError as error:  # json recurses once per level of nesting
        raise RecordingError(f"{path}: malformed (nested too deeply)") from error
    # ValueError: not UTF-8, not JSON, an integer of more than 4,300 digits, a ragged matrix
    except (ValueError, KeyError, TypeError, AttributeError, CalibrationError) as error:
        raise RecordingError(f"{path}: malformed ({error!r})") from error
    extra = {k: v for k, v in data.items() if k not in ("reference_camera", "T_reference_from_camera")}
    return GroundTruth(reference_camera=reference, T_reference_from_camera=transforms, extra=extra)

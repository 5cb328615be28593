"""``booth synth``: render a virtual booth and write it as a recording set with its ground truth.

The set is written into a hidden sibling folder and renamed into place when complete, so an
interrupted run never leaves a half-written set under the requested name.
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Literal

import numpy as np

from cameras.bag_writer import write_bag
from cameras.booth_config import BOOTH_FILE, BoothConfig, booth_config_to_toml
from cameras.db3_writer import write_db3
from cameras.errors import RecordingError
from cameras.recording_set import GROUND_TRUTH_FILE
from cameras.virtual_booth import VirtualBooth, build_booth, load_scenario, render_recording

RecordingFormat = Literal["bag", "db3"]
WRITERS = {"bag": write_bag, "db3": write_db3}


@dataclass(frozen=True, slots=True)
class SynthSummary:
    """What ``synthesize`` wrote: the folder, how many recordings, and how long it took (seconds)."""

    root: Path
    scenario: str
    recordings: int
    positions: int
    cameras: int
    elapsed_s: float


@cache
def _booth(scenario_name: str, seed: int) -> VirtualBooth:
    # each worker process builds the (deterministic) booth once and reuses it for all its tasks
    return build_booth(load_scenario(scenario_name), seed)


def _render_and_write(
    scenario_name: str,
    seed: int,
    serial: str,
    position: str,
    folder: Path,
    recording_format: RecordingFormat,
    task_index: int,
) -> Path:
    booth = _booth(scenario_name, seed)
    rng = np.random.default_rng([seed, task_index])
    path = folder / position / f"{serial}.{recording_format}"
    WRITERS[recording_format](path, render_recording(booth, serial, position, rng))
    return path


def booth_config_for(booth: VirtualBooth) -> BoothConfig:
    """The booth.toml of a virtual booth: its rows, reference and cube."""
    return BoothConfig(rows=booth.rows, reference=booth.reference_serial, cube_edge_m=booth.scenario.cube.edge_m)


def _check_output(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RecordingError(f"{out}: already exists and is not empty; nothing was overwritten")


def synthesize(
    out: Path,
    scenario: str = "standard",
    seed: int = 0,
    recording_format: RecordingFormat = "bag",
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> SynthSummary:
    """Render ``scenario`` with ``seed`` and write the recording set to the new folder ``out``.

    ``scenario`` is a bundled name or a scenario file path. Raises ScenarioError for a bad
    scenario and RecordingError when ``out`` exists and is not empty.
    """
    started = time.monotonic()
    out = Path(out)
    _check_output(out)
    booth = build_booth(load_scenario(scenario), seed)
    staging = out.parent / f".{out.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    tasks = [
        (serial, position.name)
        for position in booth.positions
        for row in booth.rows
        for serial in row
        if serial not in position.missing_serials
    ]
    for position in booth.positions:
        (staging / position.name).mkdir(parents=True, exist_ok=True)
    try:
        _run_tasks(tasks, str(scenario), seed, staging, recording_format, workers, progress)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    (staging / BOOTH_FILE).write_text(booth_config_to_toml(booth_config_for(booth)), encoding="utf-8")
    (staging / GROUND_TRUTH_FILE).write_text(json.dumps(booth.ground_truth(), indent=1), encoding="utf-8")
    if out.exists():
        out.rmdir()  # checked empty above
    staging.rename(out)
    return SynthSummary(
        out, booth.scenario.name, len(tasks), len(booth.positions), len(booth.cameras), time.monotonic() - started
    )


def _run_tasks(
    tasks: list[tuple[str, str]],
    scenario: str,
    seed: int,
    staging: Path,
    recording_format: RecordingFormat,
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    context = multiprocessing.get_context("spawn")  # librealsense must not be forked
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=context) as pool:
        futures = [
            pool.submit(_render_and_write, scenario, seed, serial, position, staging, recording_format, index)
            for index, (serial, position) in enumerate(tasks)
        ]
        for done, future in enumerate(as_completed(futures), start=1):
            future.result()
            if progress is not None:
                progress(done, len(futures))

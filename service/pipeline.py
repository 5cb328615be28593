"""One calibration run over a recording set: read, extract the cube per observation, solve, measure.

Reading and feature extraction run together in crash-isolated worker processes (both cores), one
task per camera per position, so only small cube observations (with a few hundred points of each
floor and wall plane the camera saw) cross process boundaries. The
global method (the default) starts from the paper's graph solution and refines it in one more
worker process: that process gets a single-threaded BLAS, which the sparse solver's many small
vector operations need on a loaded machine (a multi-threaded BLAS made it 2-3x slower).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from calibration.booth_frame import BoothFrame, booth_frame
from calibration.camera_model import Intrinsics
from calibration.features import FeatureParams
from calibration.graph_calibration import GraphParams, calibrate_paper
from calibration.observation import CubeObservation, RejectedObservation
from calibration.refinement import RefinementParams, assemble_result, can_refine, refine_global_details
from calibration.result import CalibrationResult
from calibration.scene_planes import ScenePlaneParams
from calibration.segmentation import SegmentationParams
from cameras.booth_config import BoothConfig
from cameras.errors import BoothConfigError, CameraError
from cameras.isolation import map_isolated
from cameras.observation_cache import (
    CachedExtraction,
    ExtractionKey,
    load_extraction,
    observe,
    recording_sha256,
    save_extraction,
)
from cameras.playback import read_recording
from cameras.recording import SensorCalibration
from cameras.recording_set import RecordingSet, open_recording_set

METHODS = ("global", "paper")
DEFAULT_METHOD = "global"  # issue 5: the global refinement with depth self-calibration
ProgressFactory = Callable[[str], Callable[[int, int], None]]


@dataclass(frozen=True, slots=True)
class ObservationOutcome:
    """One camera at one position after feature extraction, with stage times in seconds, and the
    recording's depth intrinsics and all it says about its sensors (None if it could not be read)."""

    serial: str
    position: str
    result: CubeObservation | RejectedObservation
    timings_s: Mapping[str, float]
    depth_intrinsics: Intrinsics | None = None
    sensors: SensorCalibration | None = None


@dataclass(frozen=True, slots=True, eq=False)
class CalibrationRun:
    """Everything one run produced: the solution, every observation, and where the time went (s).

    ``initial`` is the paper's graph solution the global method started from (None for "paper").
    """

    recordings: RecordingSet
    method: str
    result: CalibrationResult
    outcomes: tuple[ObservationOutcome, ...]
    stage_times_s: dict[str, float]
    initial: CalibrationResult | None = None

    @property
    def observations(self) -> list[CubeObservation]:
        return [o.result for o in self.outcomes if isinstance(o.result, CubeObservation)]

    @property
    def rejected(self) -> list[RejectedObservation]:
        return [o.result for o in self.outcomes if isinstance(o.result, RejectedObservation)]

    @property
    def depth_intrinsics(self) -> dict[str, Intrinsics]:
        """Depth intrinsics per serial, from its recordings."""
        return depth_intrinsics(self.outcomes)

    @property
    def sensors(self) -> dict[str, SensorCalibration]:
        """Intrinsics, depth-to-colour extrinsic and depth units per serial, from its recordings."""
        return sensor_calibrations(self.outcomes)

    def feature_stage_means_s(self) -> dict[str, float]:
        """Mean seconds per observation of each feature-extraction stage."""
        names = sorted({name for o in self.outcomes for name in o.timings_s})
        return {name: float(np.mean([o.timings_s.get(name, 0.0) for o in self.outcomes])) for name in names}


def segmentation_params(booth: BoothConfig) -> SegmentationParams:
    """SegmentationParams with booth.toml's ``[segmentation]`` overrides; unknown keys are named."""
    known = {f.name: f for f in fields(SegmentationParams)}
    overrides = {}
    for key, value in booth.segmentation.items():
        if key not in known:
            raise BoothConfigError(f"booth.toml: segmentation.{key}: unknown key (known: {', '.join(sorted(known))})")
        default = getattr(SegmentationParams(), key)
        overrides[key] = type(default)(value) if not isinstance(value, list) else value
    return replace(SegmentationParams(), **overrides)


def booth_feature_params(booth: BoothConfig, scene_planes: bool = True) -> FeatureParams:
    """The feature-extraction settings of a booth (booth.toml's segmentation), with or without its
    floor and walls; captures extract with exactly these, so calibrations can reuse what they kept."""
    planes = ScenePlaneParams() if scene_planes else ScenePlaneParams(max_planes=0)
    return FeatureParams(segmentation=segmentation_params(booth), planes=planes)


def observe_recording(path: Path, serial: str, position: str, key: ExtractionKey) -> ObservationOutcome:
    """Read one recording and extract the cube from its burst under ``key`` (runs in a worker process)."""
    started = time.perf_counter()
    try:
        recording = read_recording(path)
    except CameraError as error:
        return ObservationOutcome(serial, position, RejectedObservation(serial, position, str(error)), {})
    read_s = time.perf_counter() - started
    if recording.serial != serial:
        reason = f"{path}: recorded by camera {recording.serial}, but the file is named for {serial}"
        return ObservationOutcome(serial, position, RejectedObservation(serial, position, reason), {})
    diagnostics = observe(recording.frames(), position, key, clock=time.perf_counter)
    timings = {"read": read_s, **diagnostics.timings_s}
    return ObservationOutcome(serial, position, diagnostics.result, timings, recording.depth_intrinsics,
                              recording.sensors)


def kept_observation(path: Path, serial: str, position: str, key: ExtractionKey) -> ObservationOutcome | None:
    """The observation a capture kept beside the recording (``cameras.observation_cache``), if it
    was made under ``key`` (this very file, these settings); None otherwise."""
    started = time.perf_counter()
    kept = load_extraction(path, key, position)
    if kept is None or kept.result.serial != serial:
        return None
    return ObservationOutcome(serial, position, kept.result, {"kept": time.perf_counter() - started},
                              kept.depth_intrinsics, kept.sensors)


Task = tuple[Path, str, str, ExtractionKey]  # a recording to read and extract: path, serial, position, key


def extract_observations(recordings: RecordingSet, params: FeatureParams, workers: int = 2,
                         progress: Callable[[int, int], None] | None = None) -> list[ObservationOutcome]:
    """Feature extraction for every recording of the set: the results captures kept where they
    match, the rest read and extracted in ``workers`` processes."""
    booth = recordings.booth

    def look_up(position: str, serial: str, path: Path) -> ObservationOutcome | Task:
        try:  # the digest keys the kept result and seeds a new extraction alike
            key = ExtractionKey(recording_sha256(path), params, booth.cube_edge_m, booth.depth_scale.get(serial, 1.0))
        except OSError as error:
            return ObservationOutcome(serial, position, RejectedObservation(serial, position,
                                                                            f"{path}: cannot be read: {error}"), {})
        return kept_observation(path, serial, position, key) or (path, serial, position, key)

    entries = [(position, serial, path) for position, files in sorted(recordings.positions.items())
               for serial, path in sorted(files.items())]
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:  # hashing releases the GIL
        found = list(pool.map(lambda entry: look_up(*entry), entries))
    missing = [index for index, item in enumerate(found) if not isinstance(item, ObservationOutcome)]
    done = len(found) - len(missing)
    if progress is not None and done:
        progress(done, len(found))
    report = (lambda finished, _: progress(done + finished, len(found))) if progress is not None else None
    extracted = map_isolated(observe_recording, [found[i] for i in missing], workers, report) if missing else []
    for index, outcome in zip(missing, extracted, strict=True):
        if isinstance(outcome, BaseException):
            path, serial, position, _ = found[index]
            reason = f"{path}: feature extraction failed: {outcome}"
            outcome = ObservationOutcome(serial, position, RejectedObservation(serial, position, reason), {})
        found[index] = outcome
    return found  # type: ignore[return-value]  # every task was replaced by its outcome


def keep_extractions(recordings: RecordingSet, params: FeatureParams, outcomes: Sequence[ObservationOutcome]) -> int:
    """Keep each fresh extraction of ``outcomes`` (made under ``params``, e.g. by
    :func:`extract_observations`) beside its recording, as a capture keeps its cube check:
    calibrations with the same settings then read it instead of extracting again. Returns how many
    were kept now (outcomes read from a kept file already, or rejected unread, are skipped)."""
    booth = recordings.booth
    made = 0
    for outcome in outcomes:
        if "kept" in outcome.timings_s or not outcome.timings_s:
            continue  # kept already, or rejected before extraction (an unreadable file)
        path = recordings.positions[outcome.position][outcome.serial]
        factor = booth.depth_scale.get(outcome.serial, 1.0)
        key = ExtractionKey(recording_sha256(path), params, booth.cube_edge_m, factor)
        save_extraction(path, key, CachedExtraction(outcome.result, outcome.depth_intrinsics, dict(outcome.timings_s),
                                                    outcome.sensors))
        made += 1
    return made


def depth_intrinsics(outcomes: Sequence[ObservationOutcome]) -> dict[str, Intrinsics]:
    """Depth intrinsics per serial (the first recording that had them; a camera's never change)."""
    found: dict[str, Intrinsics] = {}
    for outcome in outcomes:
        if outcome.depth_intrinsics is not None:
            found.setdefault(outcome.serial, outcome.depth_intrinsics)
    return found


def sensor_calibrations(outcomes: Sequence[ObservationOutcome]) -> dict[str, SensorCalibration]:
    """What the recordings say about each camera's sensors, per serial (the first that said it)."""
    found: dict[str, SensorCalibration] = {}
    for outcome in outcomes:
        if outcome.sensors is not None:
            found.setdefault(outcome.serial, outcome.sensors)
    return found


@dataclass(frozen=True, slots=True, eq=False)
class RefinementOutcome:
    """What the refinement worker sends back: the result and its stage times in seconds."""

    result: CalibrationResult
    timings_s: dict[str, float]


def refine_in_worker(observations: Sequence[CubeObservation], initial: CalibrationResult,
                     rows: tuple[tuple[str, ...], ...], params: RefinementParams,
                     intrinsics: Mapping[str, Intrinsics]) -> RefinementOutcome:
    """The global refinement (runs in a worker process with a single-threaded BLAS)."""
    if not can_refine(initial):
        return RefinementOutcome(replace(initial, method="global"), {})
    details = refine_global_details(observations, initial, params, intrinsics, clock=time.perf_counter)
    started = time.perf_counter()
    result = assemble_result(initial, details, rows, intrinsics)
    timings = dict(details.timings_s)
    timings["global_refinement"] = timings.get("global_refinement", 0.0) + time.perf_counter() - started
    return RefinementOutcome(result, timings)


def refine(observations: Sequence[CubeObservation], initial: CalibrationResult, booth: BoothConfig,
           params: RefinementParams, intrinsics: Mapping[str, Intrinsics]) -> RefinementOutcome:
    """Run :func:`refine_in_worker` in one isolated worker process; its errors are raised here."""
    task = (list(observations), initial, booth.rows, params, dict(intrinsics))
    (outcome,) = map_isolated(refine_in_worker, [task], workers=1)
    if isinstance(outcome, BaseException):
        raise outcome
    return outcome


def run_calibration(root: Path, method: str = DEFAULT_METHOD, workers: int = 2,
                    progress: ProgressFactory | None = None,
                    feature_params: FeatureParams | None = None,
                    graph_params: GraphParams | None = None,
                    refinement_params: RefinementParams | None = None,
                    scene_planes: bool | None = None) -> CalibrationRun:
    """Calibrate the recording set at ``root`` with ``method``; bad observations are data, not errors.

    ``"global"`` (default): the paper's graph solution refined by one global least squares with
    per-camera depth self-calibration, checked on held-out positions (``refinement_params``, e.g.
    ``depth_self_calibration=False``); ``"paper"``: the graph solution alone. ``scene_planes``:
    whether feature extraction also finds the floor and walls (default: when the global solve uses
    them; the booth frame needs them too); ignored with explicit ``feature_params``.
    """
    if method not in METHODS:
        raise CameraError(f"unknown method {method!r} (available: {', '.join(METHODS)})")
    recordings = open_recording_set(Path(root))
    booth = recordings.booth
    refinement_params = refinement_params or RefinementParams()
    if scene_planes is None:
        scene_planes = method == "global" and refinement_params.scene_planes
    params = feature_params or booth_feature_params(booth, scene_planes)
    times: dict[str, float] = {}
    started = time.perf_counter()
    outcomes = extract_observations(recordings, params, workers, progress("features") if progress else None)
    times["read_and_features"] = time.perf_counter() - started
    started = time.perf_counter()
    observations = [o.result for o in outcomes if isinstance(o.result, CubeObservation)]
    rejected = [o.result for o in outcomes if isinstance(o.result, RejectedObservation)]
    result = calibrate_paper(
        observations, booth.rows, booth.reference, booth.depth_scale, graph_params or GraphParams(), rejected
    )
    times["graph_calibration"] = time.perf_counter() - started
    if method == "paper":
        return CalibrationRun(recordings, method, result, tuple(outcomes), times)
    refined = refine(observations, result, booth, refinement_params, depth_intrinsics(outcomes))
    times.update(refined.timings_s)
    return CalibrationRun(recordings, method, refined.result, tuple(outcomes), times, initial=result)


def run_booth_frame(run: CalibrationRun) -> BoothFrame:
    """The floor-aligned booth frame of a run's calibration (``calibration.booth_frame``), from the
    floor every calibrated camera saw, corrected with its estimated depth correction."""
    result = run.result
    corrections = {c.serial: c.depth_correction for c in result.cameras if c.depth_correction is not None}
    rows = run.recordings.booth.rows
    return booth_frame(run.observations, result.transforms, corrections, run.depth_intrinsics, rows)

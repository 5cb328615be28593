"""The capture manager: capture one cube position on every camera and write it durably into a session.

A session folder has the recording-set layout (DESIGN.md section 3), so ``booth calibrate SESSION``
runs on it as it is::

    <session>/booth.toml                 written once, from the backend's booth
    <session>/h<NN>-c<K>/<serial>.bag    one recording per camera per capture

Each capture of height N takes the next free ``h<NN>-c<K>`` (K one above the highest there).
Every file is written to a hidden temporary file in its own folder, fsynced, renamed into place
and the folder fsynced, so a crash leaves a complete file or none (and a stray ``.*.tmp`` that the
next capture sweeps away). Each camera is written as soon as its burst arrives; a camera that fails
never costs the others their frames: every failure is gathered into one :class:`CaptureError` keyed
by serial, raised after everything that could be written was written. A per-camera summary says
how many frames were kept, the depth fill rate and whether the cube was found (the calibration's
segmentation, the default) or seen with three faces (its whole cube model, ``SummaryLevel.FACES``:
at 848 x 480 that alone costs more than the 3 s a 12-camera capture may take).
"""

from __future__ import annotations

import dataclasses
import os
import re
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.features import FeatureParams, observe_cube_with_diagnostics
from calibration.observation import CubeObservation
from calibration.rgbd import INVALID_DEPTH_RAW
from calibration.segmentation import segment_cube
from cameras.bag_writer import write_bag
from cameras.booth_config import BOOTH_FILE, BoothConfig, booth_config_to_toml, load_booth_config
from cameras.errors import BoothConfigError, CameraDeviceError, CameraError, CaptureError, RecordingError
from cameras.interface import CameraBackend, CameraResult, capture_settings, register_backend
from cameras.recording import Recording

TEMP_SUFFIX = ".tmp"  # recording sets ignore anything but .bag/.db3, so a stray temp file is harmless
STORE_WORKERS = 2  # writer threads: lz4, fsync, OpenCV and Open3D release the GIL


class SummaryLevel(StrEnum):
    """How much of the calibration's feature extraction a capture's summary runs per camera."""

    FACES = "faces"  # the cube model on one frame: seen with three faces or not (0.2-0.6 s per 848x480 frame)
    SEGMENTATION = "segmentation"  # the cube region only (~0.03 s per frame): seen or not; the default
    NONE = "none"  # frames and fill rate only


@dataclass(frozen=True, slots=True)
class CameraSummary:
    """One camera's part of a capture. ``depth_fill_rate`` is the share of depth pixels with a
    measurement (0-1, mean over the burst); ``cube_seen`` / ``three_faces`` are None when the summary
    level did not check them; ``note`` says why the cube was not seen; ``error`` why the camera failed."""

    serial: str
    path: Path | None
    frames_kept: int = 0
    depth_fill_rate: float = 0.0
    cube_seen: bool | None = None
    three_faces: bool | None = None
    note: str = ""
    error: str | None = None


@dataclass(frozen=True, slots=True)
class PositionCapture:
    """What one capture wrote: the session position (``h<NN>-c<K>``), what the backend served
    (``source``), one summary per booth camera in booth order, and the time it took (s)."""

    session: Path
    position: str
    height: int
    source: str
    cameras: tuple[CameraSummary, ...]
    elapsed_s: float

    @property
    def written(self) -> tuple[str, ...]:
        return tuple(summary.serial for summary in self.cameras if summary.path is not None)

    @property
    def failed(self) -> tuple[str, ...]:
        return tuple(summary.serial for summary in self.cameras if summary.error is not None)


# --------------------------------------------------------------------------------------------
# Durable files


def fsync_folder(folder: Path) -> None:
    """Make a folder's entries (new, renamed or removed files) durable."""
    descriptor = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _fsync_file(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def write_durably(path: Path, write: Callable[[Path], None]) -> None:
    """``write(temp)`` into a hidden temp file beside ``path``, fsync it, rename it to ``path`` and
    fsync the folder. Refuses to replace an existing file; leaves no temp file behind on failure."""
    if path.exists():
        raise RecordingError(f"{path}: already exists; refusing to overwrite")
    temp = path.with_name(f".{path.name}.{os.getpid()}{TEMP_SUFFIX}")
    try:
        write(temp)
        _fsync_file(temp)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def write_recording_durably(path: Path, recording: Recording) -> None:
    """A recording as a ``.bag`` at ``path``, written durably (see :func:`write_durably`)."""
    write_durably(path, lambda temp: write_bag(temp, recording))


def sweep_temp_files(session: Path) -> list[Path]:
    """Remove the temp files an interrupted capture left in a session; returns what was removed."""
    stray = [p for p in session.glob(f"*/.*{TEMP_SUFFIX}")] + list(session.glob(f".*{TEMP_SUFFIX}"))
    for path in stray:
        path.unlink(missing_ok=True)
    return stray


def next_position(session: Path, height: int) -> str:
    """The next free ``h<NN>-c<K>`` for height ``height``: K one above the highest capture there."""
    pattern = re.compile(rf"h{height:02d}-c(\d+)")
    taken = [int(m[1]) for p in session.iterdir() if p.is_dir() and (m := pattern.fullmatch(p.name))]
    return f"h{height:02d}-c{max(taken, default=0) + 1}"


def reserve_position(session: Path, height: int) -> Path:
    """Create the folder of the next free position of ``height`` (race-free: mkdir is exclusive)."""
    while True:
        folder = session / next_position(session, height)
        try:
            folder.mkdir()
        except FileExistsError:
            continue  # another capture took it between listing and mkdir
        fsync_folder(session)
        return folder


def ensure_session(session: Path, booth: BoothConfig) -> None:
    """Create the session folder with booth.toml, or check that an existing one is this booth's."""
    session.mkdir(parents=True, exist_ok=True)
    path = session / BOOTH_FILE
    if path.exists():
        existing = load_booth_config(path)
        if (existing.rows, existing.reference) != (booth.rows, booth.reference):
            raise BoothConfigError(f"{path}: the session belongs to another booth (rows or reference differ)")
        return
    text = booth_config_to_toml(booth)
    write_durably(path, lambda temp: temp.write_text(text, encoding="utf-8"))


# --------------------------------------------------------------------------------------------
# Per-camera summary


def depth_fill_rate(recording: Recording) -> float:
    """Share of depth pixels with a measurement (not 0, not the saturated 65535), mean over the burst."""
    rates = [np.count_nonzero((d != 0) & (d != INVALID_DEPTH_RAW)) / d.size for d in recording.depth.images]
    return float(np.mean(rates)) if rates else 0.0


def summarise(
    recording: Recording, path: Path, position: str, level: SummaryLevel, params: FeatureParams, edge_m: float
) -> CameraSummary:
    """The summary of one camera's written burst; the cube check runs on the burst's middle frame."""
    frames = recording.frames()
    base = CameraSummary(recording.serial, path, len(frames), depth_fill_rate(recording))
    if level == SummaryLevel.NONE or not frames:
        return base
    frame = frames[len(frames) // 2]
    try:
        if level == SummaryLevel.SEGMENTATION:
            mask = segment_cube(frame, params.segmentation)
            return _with(base, cube_seen=mask.found, note=mask.reason or "")
        diagnostics = observe_cube_with_diagnostics([frame], position, edge_m=edge_m, params=params)
    except CalibrationError as error:
        return _with(base, cube_seen=False, three_faces=False, note=str(error))
    seen = diagnostics.mask is not None and diagnostics.mask.found
    if isinstance(diagnostics.result, CubeObservation):
        return _with(base, cube_seen=True, three_faces=True)
    return _with(base, cube_seen=seen, three_faces=False, note=diagnostics.result.reason)


def _with(summary: CameraSummary, **changes: object) -> CameraSummary:
    return dataclasses.replace(summary, **changes)  # type: ignore[arg-type]


def _advisory_summary(
    recording: Recording, path: Path, position: str, level: SummaryLevel, params: FeatureParams, edge_m: float
) -> CameraSummary:
    try:
        return summarise(recording, path, position, level, params, edge_m)
    except Exception as error:  # the summary only advises: its failure must not undo a written capture
        return CameraSummary(recording.serial, path, len(recording.depth.images), note=f"summary failed: {error!r}")


# --------------------------------------------------------------------------------------------
# The manager


class CaptureManager:
    """Captures cube positions from ``backend`` into the session folder ``session``.

    ``frames`` is the burst length (default: booth.toml ``[capture] frames``); ``summary`` how much
    of the feature extraction runs per camera; ``feature_params`` its thresholds.
    """

    def __init__(
        self,
        backend: CameraBackend,
        session: Path,
        frames: int | None = None,
        summary: SummaryLevel = SummaryLevel.SEGMENTATION,
        feature_params: FeatureParams | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._backend = register_backend(backend)
        self._session = Path(session)
        self._frames = frames if frames is not None else capture_settings(backend.booth).frames
        self._summary = SummaryLevel(summary)
        self._params = feature_params or FeatureParams()
        self._clock = clock

    @property
    def session(self) -> Path:
        return self._session

    def capture(self, height: int, frames: int | None = None) -> PositionCapture:
        """Capture height ``height`` on every booth camera, ``frames`` frames each, into the next
        free position folder. Raises CaptureError (holding the PositionCapture as ``result``) when
        any camera failed, after the others were written; CameraError when no camera could start."""
        started = self._clock()
        booth = self._backend.booth
        ensure_session(self._session, booth)
        sweep_temp_files(self._session)
        burst = self._backend.capture(height, frames or self._frames, booth.serials)
        folder = reserve_position(self._session, height)
        summaries, failures = self._write_all(burst.results, folder, booth)
        if not any(summary.path is not None for summary in summaries.values()):
            folder.rmdir()  # nothing written: the name stays free for the retry
            fsync_folder(self._session)
        ordered = tuple(summaries[serial] for serial in booth.serials)
        result = PositionCapture(self._session, folder.name, height, burst.source, ordered, self._clock() - started)
        if failures:
            raise CaptureError(
                f"capture {folder.name} (height {height}): {len(failures)} of {len(booth.serials)} cameras failed",
                failures,
                result,
            )
        return result

    def _write_all(
        self, results: Iterable[CameraResult], folder: Path, booth: BoothConfig
    ) -> tuple[dict[str, CameraSummary], dict[str, Exception]]:
        summaries: dict[str, CameraSummary] = {}
        failures: dict[str, Exception] = {}
        stored: dict[str, Future[CameraSummary]] = {}

        def fail(serial: str, error: Exception) -> None:
            failures[serial] = error
            summaries[serial] = CameraSummary(serial, None, error=str(error))

        # writes and cube checks run on threads while the backend delivers the next cameras
        with ThreadPoolExecutor(max_workers=STORE_WORKERS) as pool:
            try:
                for result in results:
                    if result.serial not in booth.serials or result.serial in stored or result.serial in failures:
                        continue  # only booth cameras, once each
                    if result.error is not None:
                        fail(result.serial, result.error)
                    else:
                        assert result.recording is not None  # a result without an error holds a recording
                        stored[result.serial] = pool.submit(
                            self._store, result.serial, result.recording, folder, booth.cube_edge_m
                        )
            except CameraError as error:  # the backend itself gave up mid-burst: the rest share its error
                for serial in booth.serials:
                    if serial not in stored and serial not in failures:
                        fail(serial, CameraDeviceError(serial, f"not captured: {error}"))
            for serial, future in stored.items():
                try:
                    summaries[serial] = future.result()
                except CameraDeviceError as error:
                    fail(serial, error)
        for serial in booth.serials:
            if serial not in summaries:
                fail(serial, CameraDeviceError(serial, "the backend returned no result for this camera"))
        return summaries, failures

    def _store(self, serial: str, recording: Recording, folder: Path, edge_m: float) -> CameraSummary:
        """Write one camera's burst durably, then summarise it; raises CameraDeviceError if the write fails."""
        path = folder / f"{serial}.bag"
        if recording.serial != serial:
            raise CameraDeviceError(serial, f"the burst was recorded by camera {recording.serial}")
        try:
            write_recording_durably(path, recording)
        except (RecordingError, OSError) as error:
            raise CameraDeviceError(serial, f"writing {folder.name}/{path.name} failed: {error}") from error
        return _advisory_summary(recording, path, folder.name, self._summary, self._params, edge_m)

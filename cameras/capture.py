"""The capture manager: capture one cube position on every camera and write it durably into a session.

A session folder has the recording-set layout (DESIGN.md section 3), so ``booth calibrate SESSION``
runs on it as it is::

    <session>/booth.toml                 written once, from the backend's booth
    <session>/h<NN>-c<K>/<serial>.bag    one recording per camera per capture
    <session>/h<NN>-c<K>/<serial>.features.npz   its feature extraction (``SummaryLevel.FACES``)

A capture is written into a hidden staging folder of the session (``.h<NN>-<token>.incomplete``,
which recording-set readers skip), every file durably (temp file, fsync, rename, fsync of the
folder); only when the burst is over is the staging folder renamed to the next free
``h<NN>-c<K>`` (K one above the highest there) and the session folder fsynced. So a reader, and a
crash, sees a capture whole or not at all; what an interrupted capture leaves is hidden and swept
by the next capture or by :func:`recover_session` at start-up, which also removes position
folders the service never recorded. Each camera is written as soon as its burst arrives; a
camera that fails never costs the others their frames: every failure is gathered into one
:class:`CaptureError` keyed by serial, raised after everything that could be written was written.

A full disk is different: a capture is refused before it starts when the data folder's disk has
less free space than the capture's estimated size plus ``min_free_bytes``, and a write that runs
out of space (ENOSPC, EDQUOT) abandons the whole capture, removing what it wrote; both raise
:class:`CaptureStorageError`.

A per-camera summary says how many frames were kept, the depth fill rate and whether the cube was
found (the calibration's segmentation, the default) or seen with three faces (the calibration's
whole feature extraction on the burst, ``SummaryLevel.FACES``, about 0.15 s per camera at 848 x 480;
the service's level: its result is kept beside the recording, ``cameras.observation_cache``, and the
calibration uses it instead of reading and extracting the recording again). With ``faces_later``
the capture answers once its files are placed and hands that extraction to its caller
(:class:`FaceCheck`, what the service runs after answering).
"""

from __future__ import annotations

import dataclasses
import errno
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.features import FeatureParams
from calibration.observation import CubeObservation
from calibration.rgbd import INVALID_DEPTH_RAW
from calibration.segmentation import segment_cube
from cameras.bag_writer import write_bag
from cameras.booth_config import BOOTH_FILE, BoothConfig, booth_config_to_toml, load_booth_config
from cameras.errors import BoothConfigError, CameraDeviceError, CameraError, CaptureError, RecordingError
from cameras.interface import CameraBackend, CameraResult, capture_settings, register_backend
from cameras.isolation import IsolatedPool
from cameras.observation_cache import extract_and_keep
from cameras.recording import Recording, as_stored

TEMP_SUFFIX = ".tmp"  # recording sets ignore anything but .bag/.db3, so a stray temp file is harmless
INCOMPLETE_SUFFIX = ".incomplete"  # hidden folders of a capture being written or being removed
POSITION_NAME = re.compile(r"h\d+-c\d+")
STORE_WORKERS = 2  # writer threads: lz4, fsync, OpenCV and Open3D release the GIL
OUT_OF_SPACE = (errno.ENOSPC, errno.EDQUOT)  # a write failing with these fails the whole capture
DEPTH_BYTES_PER_PIXEL = 2  # z16
COLOR_BYTES_PER_PIXEL = 3  # rgb8
RECORDING_OVERHEAD_BYTES = 256 * 1024  # a bag's device, stream and index records beside its frames


class CaptureStorageError(CameraError):
    """Raised when a capture is refused because the data folder's disk has too little free space,
    or abandoned because a write ran out of space (ENOSPC, EDQUOT). ``folder`` is where the capture
    was to be written, ``free_bytes`` the space left there and ``needed_bytes`` what the capture
    needs (None when a write failed); the message also names the camera and file of a failed write."""

    def __init__(self, message: str, folder: Path, free_bytes: int, needed_bytes: int | None = None) -> None:
        super().__init__(message, folder, free_bytes, needed_bytes)
        self.message = message
        self.folder = folder
        self.free_bytes = free_bytes
        self.needed_bytes = needed_bytes

    def __str__(self) -> str:
        return self.message


class SummaryLevel(StrEnum):
    """How much of the calibration's feature extraction a capture's summary runs per camera."""

    FACES = "faces"  # the whole feature extraction on the burst, kept for the calibration (~0.15 s per camera)
    SEGMENTATION = "segmentation"  # the cube region only (~0.03 s per frame): seen or not; the default
    NONE = "none"  # frames and fill rate only


@dataclass(frozen=True, slots=True)
class CameraSummary:
    """One camera's part of a capture. ``depth_fill_rate`` is the share of depth pixels with a
    measurement (0-1, mean over the burst); ``cube_seen`` / ``three_faces`` are None when the summary
    level did not check them; ``note`` says why the cube was not seen (or that only part of it was);
    ``error`` why the camera failed."""

    serial: str
    path: Path | None
    frames_kept: int = 0
    depth_fill_rate: float = 0.0
    cube_seen: bool | None = None
    three_faces: bool | None = None
    note: str = ""
    error: str | None = None


@dataclass(frozen=True)
class FaceCheck:
    """The ``FACES`` summaries of a placed capture's written cameras: each burst as its file holds it,
    by serial, with the file (in the placed position folder) and its depth-scale factor."""

    bursts: dict[str, tuple[Recording, Path, float]]
    params: FeatureParams
    edge_m: float

    def run(self, extractor: IsolatedPool | None = None) -> dict[str, CameraSummary]:
        """Every burst's ``FACES`` summary by serial, its extraction kept beside its file.
        ``extractor``: worker processes; without it the cameras are checked here, one after the other."""
        tasks = [(recording, path, SummaryLevel.FACES, self.params, self.edge_m, scale)
                 for recording, path, scale in self.bursts.values()]
        results = ([_advisory_summary(*task) for task in tasks] if extractor is None
                   else extractor.map(_advisory_summary, tasks))
        summaries = {}
        for (serial, (recording, path, _)), result in zip(self.bursts.items(), results, strict=True):
            if not isinstance(result, CameraSummary):  # the worker crashed twice on it
                result = CameraSummary(serial, path, len(recording.depth.images), depth_fill_rate(recording),
                                       note=f"summary failed: {result!r}")
            summaries[serial] = result
        return summaries


@dataclass(frozen=True, slots=True)
class PositionCapture:
    """What one capture wrote: the session position (``h<NN>-c<K>``), what the backend served
    (``source``), one summary per booth camera in booth order, and the time it took (s).
    ``faces_later``: the ``FACES`` summaries still to make, when the manager was asked to leave them
    for after the capture."""

    session: Path
    position: str
    height: int
    source: str
    cameras: tuple[CameraSummary, ...]
    elapsed_s: float
    faces_later: FaceCheck | None = None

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
    """Remove what interrupted captures left in a session (temp files, hidden staging folders);
    returns what was removed."""
    stray = [p for p in session.glob(f"*/.*{TEMP_SUFFIX}")] + list(session.glob(f".*{TEMP_SUFFIX}"))
    for path in stray:
        path.unlink(missing_ok=True)
    folders = [p for p in session.glob(f".*{INCOMPLETE_SUFFIX}") if p.is_dir()]
    for folder in folders:
        shutil.rmtree(folder, ignore_errors=True)
    if stray or folders:
        fsync_folder(session)
    return stray + folders


def discard_position(folder: Path) -> None:
    """Remove a position folder atomically for readers: hide it by rename, then delete it."""
    hidden = folder.with_name(f".{folder.name}-{uuid.uuid4().hex[:8]}{INCOMPLETE_SUFFIX}")
    os.rename(folder, hidden)
    fsync_folder(folder.parent)
    shutil.rmtree(hidden)


def recover_session(session: Path, recorded: Iterable[str]) -> list[Path]:
    """Start-up: sweep what interrupted captures left and discard position folders that are not in
    ``recorded`` (a crash came between placing them and recording them). Returns what was removed."""
    if not session.is_dir():
        return []
    removed = sweep_temp_files(session)
    keep = set(recorded)
    for folder in sorted(session.iterdir()):
        if folder.is_dir() and POSITION_NAME.fullmatch(folder.name) and folder.name not in keep:
            discard_position(folder)
            removed.append(folder)
    return removed


def next_position(session: Path, height: int) -> str:
    """The next free ``h<NN>-c<K>`` for height ``height``: K one above the highest capture there."""
    pattern = re.compile(rf"h{height:02d}-c(\d+)")
    taken = [int(m[1]) for p in session.iterdir() if p.is_dir() and (m := pattern.fullmatch(p.name))]
    return f"h{height:02d}-c{max(taken, default=0) + 1}"


def place_position(staging: Path, session: Path, height: int) -> Path:
    """Rename a complete staging folder to the next free position of ``height`` and fsync the
    session: the capture appears whole, at once."""
    while True:
        folder = session / next_position(session, height)
        try:
            os.rename(staging, folder)
        except OSError as error:
            if error.errno in (errno.EEXIST, errno.ENOTEMPTY):
                continue  # another capture took the name between listing and rename
            raise
        fsync_folder(session)
        return folder


# --------------------------------------------------------------------------------------------
# Free space


def estimated_capture_bytes(booth: BoothConfig, frames: int) -> int:
    """An upper bound of a capture's size on disk: every booth camera's ``frames`` uncompressed depth
    and colour frames at the booth's stream profile, plus each file's own records."""
    profile = capture_settings(booth).profile
    frame_bytes = (profile.depth_width * profile.depth_height * DEPTH_BYTES_PER_PIXEL
                   + profile.color_width * profile.color_height * COLOR_BYTES_PER_PIXEL)
    return len(booth.serials) * (frames * frame_bytes + RECORDING_OVERHEAD_BYTES)


def free_bytes(folder: Path) -> int:
    """Free space (bytes, for this user) on the disk of ``folder`` or of its nearest existing parent."""
    existing = Path(folder).absolute()
    while not existing.exists():
        existing = existing.parent
    return shutil.disk_usage(existing).free


def check_free_space(folder: Path, needed_bytes: int) -> None:
    """CaptureStorageError when the disk of ``folder`` has less than ``needed_bytes`` free."""
    free = free_bytes(folder)
    if free < needed_bytes:
        raise CaptureStorageError(
            f"capture refused: the disk of {folder} has {free} bytes free, a capture needs {needed_bytes} "
            f"({free / 2**20:.1f} MiB free, {needed_bytes / 2**20:.1f} MiB needed); free space on it first",
            Path(folder), free, needed_bytes,
        )


def out_of_space(error: BaseException) -> bool:
    """Whether ``error`` (or what it was raised from) is a write failing for lack of space."""
    chain: list[BaseException] = []
    cause: BaseException | None = error
    while cause is not None and all(cause is not earlier for earlier in chain):
        chain.append(cause)
        cause = cause.__cause__ or cause.__context__
    return any(isinstance(link, OSError) and link.errno in OUT_OF_SPACE for link in chain)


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


def summarise(recording: Recording, path: Path, level: SummaryLevel, params: FeatureParams, edge_m: float,
              depth_scale_factor: float) -> CameraSummary:
    """The summary of one camera's burst written to ``path``. ``SEGMENTATION`` checks the burst's
    middle frame; ``FACES`` runs the calibration's feature extraction on the whole burst and keeps
    its result beside the file (``cameras.observation_cache``), so the calibration need not repeat it."""
    frames = recording.frames()
    base = CameraSummary(recording.serial, path, len(frames), depth_fill_rate(recording))
    if level == SummaryLevel.NONE or not frames:
        return base
    try:
        if level == SummaryLevel.SEGMENTATION:
            mask = segment_cube(frames[len(frames) // 2], params.segmentation, edge_m)
            return _with(base, cube_seen=mask.found, note=mask.reason or "")
        diagnostics = extract_and_keep(recording, path, params, edge_m, depth_scale_factor)
    except CalibrationError as error:
        return _with(base, cube_seen=False, three_faces=False, note=str(error))
    seen = diagnostics.mask is not None and diagnostics.mask.found
    result = diagnostics.result
    if isinstance(result, CubeObservation):
        return _with(base, cube_seen=True, three_faces=result.complete,
                     note="" if result.complete else partial_view_note(result))
    return _with(base, cube_seen=seen, three_faces=False, note=diagnostics.result.reason)


def partial_view_note(observation: CubeObservation) -> str:
    """What a camera that saw fewer than three faces contributes, for the operator."""
    count = len(observation.faces)
    return (f"only {count} face{'s' if count > 1 else ''} seen: a partial view, used where other cameras "
            "fix the cube at this position")


def _with(summary: CameraSummary, **changes: object) -> CameraSummary:
    return dataclasses.replace(summary, **changes)  # type: ignore[arg-type]


def _advisory_summary(recording: Recording, path: Path, level: SummaryLevel, params: FeatureParams, edge_m: float,
                      depth_scale_factor: float) -> CameraSummary:
    try:
        return summarise(recording, path, level, params, edge_m, depth_scale_factor)
    except Exception as error:  # the summary only advises: its failure must not undo a written capture
        return CameraSummary(recording.serial, path, len(recording.depth.images), note=f"summary failed: {error!r}")


# --------------------------------------------------------------------------------------------
# The manager


class CaptureManager:
    """Captures cube positions from ``backend`` into the session folder ``session``.

    ``frames`` is the burst length (default: booth.toml ``[capture] frames``); ``summary`` how much
    of the feature extraction runs per camera; ``feature_params`` its thresholds; ``min_free_bytes``
    the free space the disk must keep beyond a capture's estimated size for the capture to start.
    ``extractor``: worker processes for the ``FACES`` summaries once the burst is written (both
    cores, no shared interpreter lock, and a crash there costs a summary, not the caller);
    without it they run in this process, one camera after the other. ``faces_later``: a capture
    answers once its files are placed and leaves its ``FACES`` summaries to its caller
    (``PositionCapture.faces_later``): they take longer than the burst itself.
    """

    def __init__(
        self,
        backend: CameraBackend,
        session: Path,
        frames: int | None = None,
        summary: SummaryLevel = SummaryLevel.SEGMENTATION,
        feature_params: FeatureParams | None = None,
        clock: Callable[[], float] = time.perf_counter,
        min_free_bytes: int = 0,
        extractor: IsolatedPool | None = None,
        faces_later: bool = False,
    ) -> None:
        self._backend = register_backend(backend)
        self._session = Path(session)
        self._frames = frames if frames is not None else capture_settings(backend.booth).frames
        self._summary = SummaryLevel(summary)
        self._params = feature_params or FeatureParams()
        self._clock = clock
        self._min_free_bytes = min_free_bytes
        self._extractor = extractor
        self._faces_later = faces_later

    @property
    def session(self) -> Path:
        return self._session

    def capture(self, height: int, frames: int | None = None) -> PositionCapture:
        """Capture height ``height`` on every booth camera, ``frames`` frames each, into the next
        free position folder. Raises CaptureError (holding the PositionCapture as ``result``) when
        any camera failed, after the others were written; CameraError when no camera could start;
        CaptureStorageError, with nothing of this capture left on disk, when the disk is (nearly) full."""
        started = self._clock()
        booth = self._backend.booth
        burst_frames = frames or self._frames
        check_free_space(self._session, estimated_capture_bytes(booth, burst_frames) + self._min_free_bytes)
        try:
            ensure_session(self._session, booth)
            sweep_temp_files(self._session)
        except OSError as error:
            if out_of_space(error):
                raise self._storage_error(f"preparing session {self._session} failed: {error}") from error
            raise
        burst = self._backend.capture(height, burst_frames, booth.serials)
        staging = self._session / f".h{height:02d}-{uuid.uuid4().hex[:8]}{INCOMPLETE_SUFFIX}"
        try:
            staging.mkdir()
            summaries, failures, written = self._write_all(burst.results, staging, booth)
            if not written:
                shutil.rmtree(staging)  # nothing written: the position's name stays free for the retry
                folder = self._session / next_position(self._session, height)
            else:
                folder = place_position(staging, self._session, height)
        except BaseException as error:
            shutil.rmtree(staging, ignore_errors=True)  # nothing of an abandoned capture is kept
            if isinstance(error, OSError) and out_of_space(error):
                raise self._storage_error(f"capture of height {height}: writing into {staging} failed: {error}") \
                    from error
            raise
        check = None
        if self._summary == SummaryLevel.FACES and written:
            check = FaceCheck({serial: (recording, folder / path.name, booth.depth_scale.get(serial, 1.0))
                               for serial, (recording, path) in written.items()}, self._params, booth.cube_edge_m)
            if not self._faces_later:
                summaries |= check.run(self._extractor)
                check = None
        ordered = tuple(_moved(summaries[serial], folder) for serial in booth.serials)
        result = PositionCapture(self._session, folder.name, height, burst.source, ordered, self._clock() - started,
                                 check)
        if failures:
            raise CaptureError(
                f"capture {folder.name} (height {height}): {len(failures)} of {len(booth.serials)} cameras failed",
                failures,
                result,
            )
        return result

    def _storage_error(self, message: str) -> CaptureStorageError:
        return CaptureStorageError(f"{message}; the capture was abandoned and nothing of it kept",
                                   self._session, free_bytes(self._session))

    def _write_all(
        self, results: Iterable[CameraResult], folder: Path, booth: BoothConfig
    ) -> tuple[dict[str, CameraSummary], dict[str, Exception], dict[str, tuple[Recording, Path]]]:
        """Write each camera's burst into ``folder``; the summaries, the failures and the written
        bursts (as stored, with their files) by serial. Raises CaptureStorageError (after draining
        the burst) when a write ran out of space."""
        summaries: dict[str, CameraSummary] = {}
        written: dict[str, tuple[Recording, Path]] = {}
        failures: dict[str, Exception] = {}
        stored: dict[str, Future[CameraSummary]] = {}
        full: list[CaptureStorageError] = []

        def fail(serial: str, error: Exception) -> None:
            failures[serial] = error
            summaries[serial] = CameraSummary(serial, None, error=str(error))

        def disk_full() -> bool:
            return bool(full) or any(f.done() and isinstance(f.exception(), CaptureStorageError)
                                     for f in stored.values())

        # writes and cube checks run on threads while the backend delivers the next cameras
        with ThreadPoolExecutor(max_workers=STORE_WORKERS) as pool:
            try:
                for result in results:
                    if result.serial not in booth.serials or result.serial in stored or result.serial in failures:
                        continue  # only booth cameras, once each
                    if result.error is not None:
                        fail(result.serial, result.error)
                    elif disk_full():
                        continue  # the capture is lost: the rest of the burst is drained, not written
                    else:
                        assert result.recording is not None  # a result without an error holds a recording
                        stored[result.serial] = pool.submit(self._store, result.serial, result.recording, folder,
                                                            booth)
            except CameraError as error:  # the backend itself gave up mid-burst: the rest share its error
                for serial in booth.serials:
                    if serial not in stored and serial not in failures:
                        fail(serial, CameraDeviceError(serial, f"not captured: {error}"))
            for serial, future in stored.items():
                try:
                    summaries[serial], written[serial] = future.result()
                except CameraDeviceError as error:
                    fail(serial, error)
                except CaptureStorageError as error:
                    full.append(error)
        if full:
            raise full[0]
        for serial in booth.serials:
            if serial not in summaries:
                fail(serial, CameraDeviceError(serial, "the backend returned no result for this camera"))
        return summaries, failures, written

    def _store(self, serial: str, recording: Recording, folder: Path,
               booth: BoothConfig) -> tuple[CameraSummary, tuple[Recording, Path]]:
        """Write one camera's burst durably and summarise it (``FACES`` summaries come later, from
        :class:`FaceCheck`); the summary and the burst as stored with its file. Raises
        CameraDeviceError if the write fails, CaptureStorageError if it ran out of space."""
        path = folder / f"{serial}.bag"
        if recording.serial != serial:
            raise CameraDeviceError(serial, f"the burst was recorded by camera {recording.serial}")
        recording = as_stored(recording)  # summarised and kept exactly as the file will hold it
        try:
            write_recording_durably(path, recording)
        except (RecordingError, OSError) as error:
            if out_of_space(error):
                raise self._storage_error(f"camera {serial}: writing {path} failed: {error}") from error
            raise CameraDeviceError(serial, f"writing {path.name} failed: {error}") from error
        level = SummaryLevel.NONE if self._summary == SummaryLevel.FACES else self._summary
        summary = _advisory_summary(recording, path, level, self._params, booth.cube_edge_m,
                                    booth.depth_scale.get(serial, 1.0))
        return summary, (recording, path)


def _moved(summary: CameraSummary, folder: Path) -> CameraSummary:
    """A summary whose file was written in the staging folder, pointing into the placed ``folder``."""
    return summary if summary.path is None else _with(summary, path=folder / summary.path.name)

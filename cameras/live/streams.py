"""One camera's continuous stream inside the camera process: a reader thread, a small ring buffer
of settled framesets, and collectors for captures.

Each camera has its own reader thread owning its pipeline: it starts the pipeline when the
camera process's manager hands it a device, reads framesets with ``try_wait_for_frames`` (which
releases the GIL) until it is told to restart or stop, then stops the pipeline itself. So one
camera blocking in the SDK (a lost DDS device's wait ignores its timeout; ``stop()`` can deadlock)
never blocks another: the manager notices a reader stuck in a call and gives the camera a fresh
reader, and the old one, should it ever return, sees that it is obsolete and stops its pipeline.

Frames count only after auto-exposure has settled (:class:`ExposureSettle`). A frameset without
its depth or its colour frame (librealsense #2280) is skipped and counted. A capture registers a
:class:`Collector` on every camera at once and gets the next N settled framesets of each that
arrive after it asked; a preview reads the newest frameset of the ring.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.rgbd import RGBDFrame
from cameras.errors import CameraConfigError, CameraDeviceError
from cameras.interface import StreamProfile
from cameras.live.faults import Problem, ProblemKind, SdkFailure, classify_sdk_error, problem_of
from cameras.live.plan import SYNC_MODE_VALUES, SyncRole
from cameras.playback import device_info, enum_name, extrinsic, intrinsics_of
from cameras.recording import DeviceInfo, Recording, StreamFrames

log = logging.getLogger(__name__)

RING_FRAMESETS = 2  # previews need the newest; one more so a reader never waits for a reader
MS_PER_S = 1000.0
STEADY_FRAMES = 5  # auto-exposure counts as converged when the actual exposure held over this many frames
STEADY_TOLERANCE = 0.02  # relative spread of the actual exposure still counted as "held"
MIN_SETTLE_FRAMES = STEADY_FRAMES  # even a converged exposure needs this many frames to be seen converged
NO_COLOR_RUN = 30  # framesets in a row without colour: the camera delivers depth only


class StreamState(StrEnum):
    """Where a camera's stream is."""

    IDLE = "idle"  # not streaming; waiting to be (re)started
    STARTING = "starting"  # pipeline.start in progress
    SETTLING = "settling"  # streaming, auto-exposure not settled yet: frames do not count
    STREAMING = "streaming"  # settled frames flow into the ring
    FAILED = "failed"  # the last start or read failed (see the problem)


class StartGate:
    """Pipelines start one at a time (librealsense has crashed starting several in parallel), and
    ``announce(serial)`` is told before each start and ``announce("")`` after, so a crash of the
    camera process inside a start is blamed on the right camera."""

    def __init__(self, announce: Callable[[str], None] | None = None) -> None:
        self._lock = threading.Lock()
        self._announce = announce or (lambda serial: None)

    @contextlib.contextmanager
    def starting(self, serial: str) -> Iterator[None]:
        with self._lock:
            self._announce(serial)
            try:
                yield
            finally:
                self._announce("")


class ExposureSettle:
    """Decides when frames count after a start: after ``warmup_frames`` frames, or earlier once
    the frames' actual exposure (metadata, where the device reports it) held steady for
    :data:`STEADY_FRAMES` frames on every stream that reports it."""

    def __init__(self, warmup_frames: int) -> None:
        self._warmup_frames = warmup_frames
        self._frames = 0
        self._history: dict[int, collections.deque[float]] = {}

    @property
    def frames(self) -> int:
        return self._frames

    def add(self, exposures: tuple[float | None, ...]) -> bool:
        """Count one frameset with each stream's actual exposure (None: not reported); True once settled."""
        self._frames += 1
        for index, exposure in enumerate(exposures):
            if exposure is not None:
                self._history.setdefault(index, collections.deque(maxlen=STEADY_FRAMES)).append(exposure)
        return self._frames >= self._warmup_frames or (self._frames >= MIN_SETTLE_FRAMES and self._converged())

    def _converged(self) -> bool:
        if not self._history:
            return False
        for values in self._history.values():
            if len(values) < STEADY_FRAMES:
                return False
            high, low = max(values), min(values)
            if high > 0 and (high - low) / high > STEADY_TOLERANCE:
                return False
        return True


@dataclass(frozen=True, slots=True, eq=False)
class Frameset:
    """One settled frameset, copied out of the SDK: depth (H, W) uint16, colour (h, w, 3) uint8 RGB,
    device timestamps (ms) and frame numbers, and the wall-clock time it arrived (s since the epoch)."""

    depth: np.ndarray
    depth_stamp_ms: float
    depth_number: int
    color: np.ndarray
    color_stamp_ms: float
    color_number: int
    domain: str
    arrived_s: float


@dataclass(frozen=True, slots=True, eq=False)
class Calibration:
    """What a started pipeline reports of its camera: device info, depth scale (m per unit), both
    streams' intrinsics and ``color_from_depth`` (4, 4)."""

    device: DeviceInfo
    depth_scale: float
    depth_intrinsics: Intrinsics
    color_intrinsics: Intrinsics
    color_from_depth: np.ndarray

    def recording(self, framesets: list[Frameset], fps: int) -> Recording:
        domain = framesets[0].domain if framesets else "hardware_clock"

        def stream(images: list[np.ndarray], stamps: list[float], numbers: list[int]) -> StreamFrames:
            return StreamFrames(tuple(images), tuple(stamps), tuple(numbers), fps, domain)

        return Recording(
            device=self.device,
            depth_scale=self.depth_scale,
            depth_intrinsics=self.depth_intrinsics,
            depth=stream([f.depth for f in framesets], [f.depth_stamp_ms for f in framesets],
                         [f.depth_number for f in framesets]),
            color_intrinsics=self.color_intrinsics,
            color=stream([f.color for f in framesets], [f.color_stamp_ms for f in framesets],
                         [f.color_number for f in framesets]),
            color_from_depth=self.color_from_depth,
        )

    def frame(self, frameset: Frameset) -> RGBDFrame:
        return RGBDFrame(
            serial=self.device.serial,
            depth_raw=frameset.depth,
            depth_scale=self.depth_scale,
            depth_intrinsics=self.depth_intrinsics,
            color_rgb=frameset.color,
            color_intrinsics=self.color_intrinsics,
            color_from_depth=self.color_from_depth,
            depth_timestamp_ms=frameset.depth_stamp_ms,
            color_timestamp_ms=frameset.color_stamp_ms,
            depth_frame_number=frameset.depth_number,
            color_frame_number=frameset.color_number,
        )


class Collector:
    """The next ``wanted`` settled framesets of one camera, from when it was registered."""

    def __init__(self, wanted: int) -> None:
        self.wanted = wanted
        self.framesets: list[Frameset] = []
        self.done = threading.Event()

    def add(self, frameset: Frameset) -> bool:
        """Take a frameset; True when complete."""
        if len(self.framesets) < self.wanted:
            self.framesets.append(frameset)
        if len(self.framesets) >= self.wanted:
            self.done.set()
            return True
        return False


@dataclass(frozen=True, slots=True)
class StreamStatus:
    """A snapshot of one camera's stream. Times: ``last_frame_s`` wall clock of its last settled
    frameset (s since the epoch); ``silent_s`` seconds since its last frameset of any kind while
    streaming; ``in_sdk_s`` how long the reader has been inside one SDK call (0 when outside)."""

    serial: str
    state: StreamState
    problem: Problem | None
    settle_frames: int
    last_frame_s: float | None
    silent_s: float
    in_sdk_s: float
    sdk_call: str
    dropped_frames: int
    skipped_framesets: int
    starts: int
    stops: int
    restarts: int
    replaced_readers: int
    temperature_c: float | None
    framesets: int = 0  # complete framesets read since the stream was made (settling or not): fps over a window
    last_stamp_ms: float | None = None  # the device timestamp of the newest settled frameset ...
    timestamp_domain: str = ""  # ... and its domain: against last_frame_s, the host's clock offset


@dataclass(slots=True)
class _Counters:
    framesets: int = 0
    starts: int = 0
    stops: int = 0
    restarts: int = 0
    replaced_readers: int = 0
    dropped_frames: int = 0
    skipped_framesets: int = 0


@dataclass(slots=True)
class _Reading:
    """What the reader of one pipeline keeps between framesets."""

    settle: ExposureSettle
    last_depth_number: int | None = None
    no_color_run: int = 0
    last_any_s: float = field(default_factory=time.monotonic)


class CameraStream:
    """One camera's pipeline and its reader thread (camera process). ``rs`` is pyrealsense2 (or a
    fake), ``context`` its context; the manager calls :meth:`give` with a device to start,
    :meth:`restart`, :meth:`replace_reader` and :meth:`stop`."""

    def __init__(
        self,
        serial: str,
        rs: Any,
        context: Any,
        profile: StreamProfile,
        warmup_frames: int,
        frame_timeout_s: float,
        role: SyncRole = SyncRole.DEFAULT,
        wall_clock: Callable[[], float] = time.time,
        starts: StartGate | None = None,
    ) -> None:
        self.serial = serial
        self._rs, self._context = rs, context
        self._profile = profile
        self._warmup_frames = warmup_frames
        self._timeout_ms = round(frame_timeout_s * MS_PER_S)
        self.role = role
        self._wall_clock = wall_clock
        self._starts = starts or StartGate()
        self._lock = threading.Condition()
        self._generation = 0
        self._thread: threading.Thread | None = None
        self._wanted = False
        self._device: Any = None
        self._restart_reason = ""
        self._state = StreamState.IDLE
        self._problem: Problem | None = None
        self._ring: collections.deque[Frameset] = collections.deque(maxlen=RING_FRAMESETS)
        self._collectors: list[Collector] = []
        self._calibration: Calibration | None = None
        self._counters = _Counters()
        self._reading: _Reading | None = None
        self._in_sdk: tuple[str, float] | None = None
        self._last_frame_s: float | None = None
        self._active_sensor: Any = None
        self.temperature_c: float | None = None
        self.usb_type = ""

    # -- the manager's side ------------------------------------------------------------------

    def give(self, device: Any, usb_type: str = "") -> None:
        """Start streaming from ``device`` (the listed device of this serial)."""
        with self._lock:
            self._wanted = True
            self._device = device
            self.usb_type = usb_type
            if self._thread is None or not self._thread.is_alive():
                self._spawn()
            self._lock.notify_all()

    def restart(self, reason: str) -> None:
        """Stop the pipeline (the reader does, at its next frame or timeout) and wait for a device again."""
        with self._lock:
            streaming = self._state in (StreamState.SETTLING, StreamState.STREAMING, StreamState.STARTING)
            if streaming and not self._restart_reason:
                self._restart_reason = reason
                self._counters.restarts += 1
                log.warning("camera %s: restarting its stream: %s", self.serial, reason)
                self._lock.notify_all()

    def replace_reader(self, reason: str) -> None:
        """Abandon a reader stuck inside the SDK and start a fresh one (it waits for a device)."""
        with self._lock:
            self._counters.replaced_readers += 1
            log.warning("camera %s: its reader is stuck in %s; a new reader takes over (%s)",
                        self.serial, self._in_sdk[0] if self._in_sdk else "the SDK", reason)
            self._in_sdk = None
            self._state = StreamState.IDLE
            self._spawn()

    def stop(self) -> threading.Thread | None:
        """Stop streaming: the reader stops its pipeline at its next frame or timeout. Returns the
        reader to join (None when there is none); one that never ends is left behind, daemonic."""
        with self._lock:
            self._wanted = False
            self._device = None
            self._generation += 1
            thread, self._thread = self._thread, None
            self._state = StreamState.IDLE
            self._reading = None
            self._in_sdk = None
            self._lock.notify_all()
            for collector in self._collectors:
                collector.done.set()
        return thread

    def fail(self, problem: Problem) -> None:
        """Record a problem found outside the reader (e.g. by enumeration)."""
        with self._lock:
            if self._problem is None or self._problem.kind != problem.kind:  # its detail may count seconds
                log.warning("camera %s: %s", self.serial, problem.describe())
            self._problem = problem
            if self._state == StreamState.IDLE:
                self._state = StreamState.FAILED

    # -- captures and previews -----------------------------------------------------------------

    def add_collector(self, frames: int) -> Collector:
        collector = Collector(frames)
        with self._lock:
            self._collectors.append(collector)
        return collector

    def remove_collector(self, collector: Collector) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._collectors.remove(collector)

    def recording(self, collector: Collector) -> Recording | None:
        """The collector's framesets as a Recording (None when it holds none or nothing started)."""
        with self._lock:
            calibration = self._calibration
        if calibration is None or not collector.framesets:
            return None
        return calibration.recording(collector.framesets, self._profile.fps)

    def latest(self) -> RGBDFrame | None:
        """The newest settled frameset as a frame (None before the first)."""
        with self._lock:
            if not self._ring or self._calibration is None:
                return None
            return self._calibration.frame(self._ring[-1])

    def status(self) -> StreamStatus:
        with self._lock:
            now = time.monotonic()
            streaming = self._state in (StreamState.SETTLING, StreamState.STREAMING) and self._reading is not None
            silent = now - self._reading.last_any_s if streaming and self._reading is not None else 0.0
            call, entered = self._in_sdk if self._in_sdk is not None else ("", now)
            counters = self._counters
            newest = self._ring[-1] if self._ring else None
            return StreamStatus(
                self.serial, self._state, self._problem,
                self._reading.settle.frames if self._reading is not None else 0,
                self._last_frame_s, silent, now - entered, call,
                counters.dropped_frames, counters.skipped_framesets, counters.starts, counters.stops,
                counters.restarts, counters.replaced_readers, self.temperature_c, counters.framesets,
                newest.depth_stamp_ms if newest is not None else None, newest.domain if newest is not None else "",
            )

    def depth_sensor(self) -> Any:
        """The streaming device's depth sensor (for reading options), or None."""
        with self._lock:
            return self._active_sensor

    # -- the reader thread ---------------------------------------------------------------------

    def _spawn(self) -> None:
        self._generation += 1
        generation = self._generation
        self._thread = threading.Thread(
            target=self._run, args=(generation,), name=f"camera-{self.serial}-reader", daemon=True
        )
        self._thread.start()

    def _current(self, generation: int) -> bool:
        return generation == self._generation

    def _startable(self) -> bool:
        return self._wanted and self._device is not None

    def _run(self, generation: int) -> None:
        while True:
            with self._lock:
                self._lock.wait_for(lambda: not self._current(generation) or self._startable())
                if not self._current(generation):
                    return
                device, self._device = self._device, None
                self._restart_reason = ""
                self._state = StreamState.STARTING
            pipeline = self._start(device, generation)
            if pipeline is None:
                continue
            try:
                self._read(pipeline, generation)
            finally:
                self._stop(pipeline, generation)

    @contextlib.contextmanager
    def _sdk(self, call: str, generation: int) -> Iterator[None]:
        """Mark the current reader as inside an SDK call (the manager watches how long)."""
        with self._lock:
            if self._current(generation):
                self._in_sdk = (call, time.monotonic())
        try:
            yield
        finally:
            with self._lock:
                if self._current(generation):
                    self._in_sdk = None

    def _start(self, device: Any, generation: int) -> Any:
        try:
            with self._sdk("configure", generation):
                sensor = self._configure(device)
            config = self._rs.config()
            config.enable_device(self.serial)
            profile = self._profile
            config.enable_stream(self._rs.stream.depth, profile.depth_width, profile.depth_height,
                                 self._rs.format.z16, profile.fps)
            config.enable_stream(self._rs.stream.color, profile.color_width, profile.color_height,
                                 self._rs.format.rgb8, profile.fps)
            pipeline = self._rs.pipeline(self._context)
            with self._starts.starting(self.serial), self._sdk("start", generation):
                pipeline_profile = pipeline.start(config)
            calibration = self._calibration_of(device, sensor, pipeline_profile)
        except CameraDeviceError as error:
            self._start_failed(generation, Problem(ProblemKind.UNSUPPORTED, error.message,
                                                   "change booth.toml [capture]"))
            return None
        except RuntimeError as error:
            self._start_failed(generation, self._start_problem(device, error))
            return None
        with self._lock:
            self._counters.starts += 1
            if not self._current(generation):
                obsolete = True
            else:
                obsolete = False
                self._calibration = calibration
                self._active_sensor = sensor
                self._reading = _Reading(ExposureSettle(self._warmup_frames))
                self._state = StreamState.SETTLING  # its problem, if any, stays until a settled frameset
        if obsolete:
            self._stop(pipeline, generation)
            return None
        log.info("camera %s: streaming %dx%d depth + %dx%d colour at %d fps%s", self.serial,
                 self._profile.depth_width, self._profile.depth_height, self._profile.color_width,
                 self._profile.color_height, self._profile.fps,
                 f" ({self.role} of hardware sync)" if self.role != SyncRole.DEFAULT else "")
        return pipeline

    def _start_problem(self, device: Any, error: RuntimeError) -> Problem:
        kind = classify_sdk_error(error)
        if kind == SdkFailure.UNSUPPORTED and not _has_color_sensor(device):
            return Problem(ProblemKind.NO_COLOR, f"the camera has no colour sensor (depth only): start: {error}",
                           "check the camera (or its camera-host): a capture needs depth and colour")
        return problem_of(kind, f"start: {error}", self.usb_type)

    def _start_failed(self, generation: int, problem: Problem) -> None:
        with self._lock:
            if self._current(generation):
                self._state = StreamState.FAILED
                self._problem = problem
        log.warning("camera %s: %s", self.serial, problem.describe())

    def _configure(self, device: Any) -> Any:
        """Set the depth sensor's options: the visual preset first (a preset sets depth units and
        the emitter too, so it would undo them), then depth units, the emitter and sync."""
        option = self._rs.option
        sensor = device.first_depth_sensor()
        profile = self._profile
        if profile.visual_preset is not None:
            preset = getattr(self._rs.rs400_visual_preset, profile.visual_preset, None)
            if preset is None:
                raise CameraConfigError(self.serial, f"unknown visual preset {profile.visual_preset!r}")
            _set(sensor, option.visual_preset, float(int(preset)), self.serial)
        _set(sensor, option.depth_units, profile.depth_units_m, self.serial)
        _set(sensor, option.emitter_enabled, 1.0 if profile.emitter else 0.0, self.serial)
        synced = _set(sensor, option.inter_cam_sync_mode, SYNC_MODE_VALUES[self.role], self.serial)
        if not synced and self.role != SyncRole.DEFAULT:
            raise CameraConfigError(self.serial, "hardware sync requested, but the camera has no inter_cam_sync_mode")
        return sensor

    def _calibration_of(self, device: Any, sensor: Any, pipeline_profile: Any) -> Calibration:
        depth_profile = pipeline_profile.get_stream(self._rs.stream.depth)
        color_profile = pipeline_profile.get_stream(self._rs.stream.color)
        return Calibration(
            device=device_info(self._rs, device),
            depth_scale=float(sensor.as_depth_sensor().get_depth_scale()),
            depth_intrinsics=intrinsics_of(depth_profile),
            color_intrinsics=intrinsics_of(color_profile),
            color_from_depth=extrinsic(depth_profile, color_profile),
        )

    def _read(self, pipeline: Any, generation: int) -> None:
        while True:
            with self._lock:
                if not self._current(generation) or not self._wanted or self._restart_reason:
                    return
            try:
                with self._sdk("try_wait_for_frames", generation):
                    received, frameset = pipeline.try_wait_for_frames(self._timeout_ms)
            except RuntimeError as error:
                with self._lock:
                    if self._current(generation):
                        self._state = StreamState.FAILED
                        self._problem = problem_of(classify_sdk_error(error), f"frames: {error}", self.usb_type)
                log.warning("camera %s: reading frames failed: %s", self.serial, error)
                return
            if received:
                self._accept(frameset, generation)

    def _accept(self, frameset: Any, generation: int) -> None:
        depth, color = frameset.get_depth_frame(), frameset.get_color_frame()
        now = time.monotonic()
        if not depth or not color:  # librealsense #2280: a frameset can lack a stream
            self._skipped(generation, missing_color=bool(depth) and not color, now=now)
            return
        copied = Frameset(
            np.asanyarray(depth.get_data()).copy(), float(depth.get_timestamp()), int(depth.get_frame_number()),
            np.asanyarray(color.get_data()).copy(), float(color.get_timestamp()), int(color.get_frame_number()),
            enum_name(depth.get_frame_timestamp_domain()), self._wall_clock(),
        )
        exposures = (self._exposure(depth), self._exposure(color))
        with self._lock:
            reading = self._reading
            if not self._current(generation) or reading is None:
                return
            reading.last_any_s = now
            reading.no_color_run = 0
            self._counters.framesets += 1
            if reading.last_depth_number is not None:
                self._counters.dropped_frames += max(0, copied.depth_number - reading.last_depth_number - 1)
            reading.last_depth_number = copied.depth_number
            if self._state == StreamState.SETTLING:
                if not reading.settle.add(exposures):
                    return
                self._state = StreamState.STREAMING
                log.info("camera %s: settled after %d frames", self.serial, reading.settle.frames)
            self._ring.append(copied)
            self._last_frame_s = copied.arrived_s
            self._problem = None  # a complete, settled frameset: whatever was wrong is over
            self._collectors = [collector for collector in self._collectors if not collector.add(copied)]

    def _skipped(self, generation: int, missing_color: bool, now: float) -> None:
        with self._lock:
            reading = self._reading
            if not self._current(generation) or reading is None:
                return
            reading.last_any_s = now
            self._counters.skipped_framesets += 1
            reading.no_color_run = reading.no_color_run + 1 if missing_color else 0
            if reading.no_color_run == NO_COLOR_RUN:
                self._problem = Problem(ProblemKind.NO_COLOR,
                                        f"{NO_COLOR_RUN} framesets in a row without a colour frame",
                                        "check the colour sensor (or the camera-host): a capture needs colour")
                log.warning("camera %s: %s", self.serial, self._problem.describe())

    def _exposure(self, frame: Any) -> float | None:
        key = getattr(getattr(self._rs, "frame_metadata_value", None), "actual_exposure", None)
        if key is None:
            return None
        try:
            if frame.supports_frame_metadata(key):
                return float(frame.get_frame_metadata(key))
        except RuntimeError:
            return None
        return None

    def _stop(self, pipeline: Any, generation: int) -> None:
        try:
            with self._sdk("stop", generation):
                pipeline.stop()
        except RuntimeError as error:  # a pipeline whose camera left the bus raises on stop
            log.info("camera %s: stop: %s", self.serial, error)
        with self._lock:
            self._counters.stops += 1
            if self._current(generation):
                self._reading = None
                self._active_sensor = None
                if self._state != StreamState.FAILED:
                    self._state = StreamState.IDLE


def _set(sensor: Any, option: Any, value: float, serial: str = "") -> bool:
    """Set ``option`` where the sensor has it; False where it has not. A read-only option (a DDS
    device's depth units) is left as the device has it: the recording keeps the device's own value."""
    if not sensor.supports(option):
        return False
    read_only = getattr(sensor, "is_option_read_only", None)
    if read_only is not None and read_only(option):
        kept = sensor.get_option(option)
        if kept != value:
            log.info("camera %s: %s is read-only: kept at %s (not %s)", serial, option, kept, value)
        return True
    sensor.set_option(option, value)
    return True


def _has_color_sensor(device: Any) -> bool:
    try:
        return any(sensor.is_color_sensor() for sensor in device.query_sensors())
    except RuntimeError:
        return True  # cannot tell: keep the SDK's own message

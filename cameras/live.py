"""The live backend: the booth's RealSense cameras through pyrealsense2, in one supervised process.

librealsense can crash its process on an unplug, deadlock in ``pipeline.stop()`` and segfault
when pipelines start in parallel. So every pyrealsense2 call runs in ONE spawned camera process
(:func:`serve`, :class:`CameraServer`); the API process talks to it over a pipe with a timeout on
every message (:class:`Supervisor`), kills it when it crashes or hangs, and starts a fresh one on
the next call or from the :class:`Watchdog`. The camera process streams progress events (started,
a tick per frameset, each camera's result, stopped), so a hang is noticed within seconds and a
camera whose burst is complete keeps its frames even if ``stop()`` then deadlocks.

USB bandwidth: 12 D4xx at 1280 x 720 do not all stream on one host. For the still cube the
booth is captured camera by camera or in small groups (booth.toml ``[capture] group_size``),
pipelines started one at a time and each stopped after its burst; within a group, hardware sync
(``inter_cam_sync_mode``) makes the first camera master and the others slaves. Frames are waited
for with ``try_wait_for_frames`` and a timeout, never the raising wait. A camera that stops
delivering is reported by serial within the frame timeout, as unplugged if it has left the device
list; after a failure it gets at most one ``hardware_reset`` (and at most a few per day), and a
camera that reappears is used again once it has enumerated completely and stayed so for
``replug_settle_s``.

The pure parts (planning, device mapping, error mapping, reset policy, replug tracking, the
supervisor) are unit-tested with a fake ``rs`` module injected at the SDK boundary through
``rs_loader``; ``tests/hardware`` is the suite a booth owner runs on the real booth.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cameras.booth_config import BoothConfig
from cameras.errors import (
    CameraConfigError,
    CameraDeviceError,
    CameraError,
    CameraProcessError,
    CameraUnavailableError,
    FrameTimeoutError,
)
from cameras.interface import (
    Burst,
    CameraHealth,
    CameraResult,
    CameraState,
    CaptureSettings,
    StreamProfile,
    capture_settings,
)
from cameras.playback import device_info, enum_name, extrinsic, intrinsics_of
from cameras.recording import DeviceInfo, Recording, StreamFrames

START_TIMEOUT_S = 10.0  # pipeline.start on a D4xx takes 1-3 s, longer just after a reset
STOP_TIMEOUT_S = 5.0  # stop() returns within about 0.5 s; much longer is librealsense's known deadlock
ENUMERATE_TIMEOUT_S = 5.0  # query_devices answers in well under a second unless a device is wedged
PROCESS_START_TIMEOUT_S = 30.0  # spawning and importing pyrealsense2 + numpy on a busy booth PC
IPC_MARGIN_S = 2.0  # pickling an 848x480 burst through the pipe plus scheduling jitter
KILL_GRACE_S = 2.0  # after SIGTERM, before SIGKILL
REPLUG_SETTLE_S = 3.0  # a replugged D4xx enumerates its sensors over 1-2 s; wait until it stayed complete
SECONDS_PER_DAY = 86_400.0
MS_PER_S = 1000.0
READY = "ready"  # the first message of a camera process that loaded the SDK


class CameraProcessDownError(CameraError):
    """Raised by the Supervisor when the camera process crashed, hung past a timeout or did not start;
    the process has been stopped and is started afresh on the next call."""


@dataclass(frozen=True, slots=True)
class LiveTiming:
    """Every timeout of the live backend, seconds."""

    frame_timeout_s: float = 2.0
    start_timeout_s: float = START_TIMEOUT_S
    stop_timeout_s: float = STOP_TIMEOUT_S
    enumerate_timeout_s: float = ENUMERATE_TIMEOUT_S
    process_start_timeout_s: float = PROCESS_START_TIMEOUT_S
    ipc_margin_s: float = IPC_MARGIN_S
    kill_grace_s: float = KILL_GRACE_S
    replug_settle_s: float = REPLUG_SETTLE_S

    @property
    def message_timeout_s(self) -> float:
        """Longest silence of the camera process during a capture: it reports after every start,
        frameset wait and stop, so anything longer is a hang."""
        return max(self.start_timeout_s, self.frame_timeout_s, self.stop_timeout_s) + self.ipc_margin_s


# --------------------------------------------------------------------------------------------
# Planning (pure)


class SyncRole(StrEnum):
    """A camera's part in hardware sync (D4xx ``inter_cam_sync_mode``)."""

    DEFAULT = "default"  # free running
    MASTER = "master"  # drives the sync cable
    SLAVE = "slave"  # follows the master's trigger


SYNC_MODE_VALUES = {SyncRole.DEFAULT: 0.0, SyncRole.MASTER: 1.0, SyncRole.SLAVE: 2.0}  # D4xx option values


@dataclass(frozen=True, slots=True)
class CaptureGroup:
    """Cameras that stream together, in start order, with their sync roles."""

    serials: tuple[str, ...]
    roles: tuple[SyncRole, ...]

    def __post_init__(self) -> None:
        if len(self.serials) != len(self.roles) or not self.serials:
            raise ValueError("a capture group has one role per camera and at least one camera")
        if list(self.roles).count(SyncRole.MASTER) > 1:
            raise ValueError("a capture group has at most one master")


def plan_groups(serials: Sequence[str], group_size: int, hardware_sync: bool) -> tuple[CaptureGroup, ...]:
    """Split ``serials`` (in order) into groups of at most ``group_size``; with ``hardware_sync`` a
    group of two or more has its first camera as master and the others as slaves."""
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, not {group_size}")
    groups = []
    for start in range(0, len(serials), group_size):
        members = tuple(serials[start : start + group_size])
        if hardware_sync and len(members) > 1:
            roles = (SyncRole.MASTER,) + (SyncRole.SLAVE,) * (len(members) - 1)
        else:
            roles = (SyncRole.DEFAULT,) * len(members)
        groups.append(CaptureGroup(members, roles))
    return tuple(groups)


@dataclass(frozen=True, slots=True)
class DeviceMap:
    """Connected cameras against booth.toml: each present one's (row, column), and by serial the
    booth cameras that are missing and the connected cameras booth.toml does not know."""

    positions: dict[str, tuple[int, int]]
    missing: tuple[str, ...]
    unknown: tuple[str, ...]

    def describe(self) -> str:
        parts = [f"{len(self.positions)} booth cameras connected"]
        if self.missing:
            parts.append(f"missing: {', '.join(self.missing)}")
        if self.unknown:
            parts.append(f"not in booth.toml: {', '.join(self.unknown)}")
        return "; ".join(parts)


def map_devices(booth: BoothConfig, connected: Sequence[str]) -> DeviceMap:
    """Map connected serials onto the booth's rows and columns."""
    present = set(connected)
    positions = {serial: booth.position_of(serial) for serial in booth.serials if serial in present}
    missing = tuple(serial for serial in booth.serials if serial not in present)
    unknown = tuple(sorted(present - set(booth.serials)))
    return DeviceMap(positions, missing, unknown)


def burst_call_budget_s(timing: LiveTiming, cameras: int, frames: int) -> float:
    """Worst case of one group's capture (s): every start, every frameset wait and every stop at its timeout."""
    return cameras * (timing.start_timeout_s + frames * timing.frame_timeout_s + timing.stop_timeout_s)


# --------------------------------------------------------------------------------------------
# Error mapping (pure)


class SdkFailure(StrEnum):
    """What a pyrealsense2 RuntimeError means for the camera."""

    DISCONNECTED = "disconnected"
    BUSY = "busy"
    TIMEOUT = "timeout"
    UNSUPPORTED = "unsupported"
    OTHER = "other"


# pyrealsense2 raises plain RuntimeError; its message is all there is to tell the cases apart
SDK_MESSAGES = (
    ("no such device", SdkFailure.DISCONNECTED),
    ("no device connected", SdkFailure.DISCONNECTED),
    ("disconnected", SdkFailure.DISCONNECTED),
    ("device or resource busy", SdkFailure.BUSY),
    ("failed to set power state", SdkFailure.BUSY),
    ("resource temporarily unavailable", SdkFailure.BUSY),
    ("didn't arrive", SdkFailure.TIMEOUT),
    ("timeout", SdkFailure.TIMEOUT),
    ("couldn't resolve requests", SdkFailure.UNSUPPORTED),
    ("doesn't support", SdkFailure.UNSUPPORTED),
    ("not supported", SdkFailure.UNSUPPORTED),
    ("invalid value", SdkFailure.UNSUPPORTED),
    ("out of range", SdkFailure.UNSUPPORTED),
)


def classify_sdk_error(error: BaseException) -> SdkFailure:
    """Classify an SDK exception by its message."""
    text = str(error).lower()
    return next((kind for pattern, kind in SDK_MESSAGES if pattern in text), SdkFailure.OTHER)


def map_sdk_error(serial: str, error: BaseException, stage: str) -> CameraDeviceError:
    """The camera-layer error for an SDK exception raised at ``stage`` (``"start"``, ``"frames"``...),
    naming the camera and chained to the SDK error."""
    kind = classify_sdk_error(error)
    message = f"{stage}: {error}"
    mapped: CameraDeviceError
    if kind in (SdkFailure.DISCONNECTED, SdkFailure.BUSY):
        mapped = CameraUnavailableError(serial, f"{message} ({kind})")
    elif kind == SdkFailure.TIMEOUT:
        mapped = FrameTimeoutError(serial, message)
    elif kind == SdkFailure.UNSUPPORTED:
        mapped = CameraConfigError(serial, f"{message} (the stream profile or an option is not supported)")
    else:
        mapped = CameraDeviceError(serial, message)
    mapped.__cause__ = error
    return mapped


def reset_worthy(error: CameraDeviceError, enumerated: bool) -> bool:
    """Whether a hardware reset may cure the failure: the camera is still listed and did not simply
    refuse the profile (a reset cannot change that) nor vanish (a vanished device cannot be reset)."""
    return enumerated and not isinstance(error, CameraConfigError)


# --------------------------------------------------------------------------------------------
# Reset policy and replug tracking (pure, clocks injected)


class ResetPolicy:
    """At most one ``hardware_reset`` per failure of a camera (a failure lasts until its next good
    burst) and at most ``max_per_day`` per camera in any 24 h. ``clock`` is monotonic seconds."""

    def __init__(self, max_per_day: int, clock: Callable[[], float] = time.monotonic) -> None:
        self._max_per_day = max_per_day
        self._clock = clock
        self._resets: dict[str, collections.deque[float]] = {}
        self._reset_this_failure: set[str] = set()

    def claim(self, serial: str) -> bool:
        """True (and counted) when ``serial`` may be reset now."""
        if serial in self._reset_this_failure:
            return False
        now = self._clock()
        history = self._resets.setdefault(serial, collections.deque())
        while history and history[0] <= now - SECONDS_PER_DAY:
            history.popleft()
        if len(history) >= self._max_per_day:
            return False
        history.append(now)
        self._reset_this_failure.add(serial)
        return True

    def succeeded(self, serial: str) -> None:
        """The camera delivered a good burst: its failure is over."""
        self._reset_this_failure.discard(serial)

    def resets_today(self, serial: str) -> int:
        now = self._clock()
        return sum(1 for stamp in self._resets.get(serial, ()) if stamp > now - SECONDS_PER_DAY)


class DeviceTracker:
    """Which cameras may be used: listed with all their sensors, and, after having gone (unplug,
    reset), listed completely again for ``settle_s``. Cameras seen at the first update are settled."""

    def __init__(self, settle_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._settle_s = settle_s
        self._clock = clock
        self._complete_since: dict[str, float] = {}
        self._incomplete: set[str] = set()
        self._first = True

    def update(self, listed: Mapping[str, bool]) -> None:
        """``listed`` maps every enumerated serial to whether all its sensors are there."""
        now = self._clock()
        for serial in list(self._complete_since):
            if not listed.get(serial, False):
                del self._complete_since[serial]
        self._incomplete = {serial for serial, complete in listed.items() if not complete}
        for serial, complete in listed.items():
            if complete and serial not in self._complete_since:
                self._complete_since[serial] = -np.inf if self._first else now
        self._first = False

    def forget(self, serial: str) -> None:
        """The camera is about to leave the list (a hardware reset): it must come back and settle."""
        self._complete_since.pop(serial, None)

    def usable(self, serial: str) -> bool:
        since = self._complete_since.get(serial)
        return since is not None and self._clock() - since >= self._settle_s

    def why_not(self, serial: str) -> str:
        """Why ``serial`` is not usable (empty when it is)."""
        if self.usable(serial):
            return ""
        if serial in self._incomplete:
            return "re-enumerating: not all its sensors are listed yet"
        if serial in self._complete_since:
            waited = self._clock() - self._complete_since[serial]
            return f"reappeared {waited:.1f} s ago; used again after {self._settle_s:g} s"
        return "not connected"


# --------------------------------------------------------------------------------------------
# The camera process: every pyrealsense2 call happens here


def load_pyrealsense2() -> Any:
    """The real SDK (the default ``rs_loader``); imported only inside the camera process."""
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK is loaded in the camera process only

    return rs


@dataclass(frozen=True, slots=True)
class BurstStats:
    """What the camera process measured during a burst: frame-number gaps, temperature (deg C) and
    the wall-clock time (s since the epoch) of the last frame."""

    dropped_frames: int
    temperature_c: float | None
    last_frame_time_s: float


@dataclass(slots=True)
class _StreamBuffer:
    images: list[np.ndarray] = field(default_factory=list)
    stamps_ms: list[float] = field(default_factory=list)
    numbers: list[int] = field(default_factory=list)
    domain: str = "hardware_clock"

    def add(self, frame: Any) -> None:
        self.images.append(np.asanyarray(frame.get_data()).copy())
        self.stamps_ms.append(float(frame.get_timestamp()))
        self.numbers.append(int(frame.get_frame_number()))
        self.domain = enum_name(frame.get_frame_timestamp_domain())

    def frames(self, fps: int) -> StreamFrames:
        return StreamFrames(tuple(self.images), tuple(self.stamps_ms), tuple(self.numbers), fps, self.domain)

    def gaps(self) -> int:
        return int(sum(max(0, b - a - 1) for a, b in zip(self.numbers, self.numbers[1:], strict=False)))


@dataclass(slots=True)
class _Streaming:
    serial: str
    device: Any
    pipeline: Any
    profile: Any
    depth: _StreamBuffer = field(default_factory=_StreamBuffer)
    color: _StreamBuffer = field(default_factory=_StreamBuffer)


Emit = Callable[..., None]


class CameraServer:
    """The SDK side, run inside the camera process; ``rs`` is pyrealsense2 or a fake of it."""

    def __init__(self, rs: Any, wall_clock: Callable[[], float] = time.time) -> None:
        self.rs = rs
        self.context = rs.context()
        self._wall_clock = wall_clock

    def handle(self, op: str, args: tuple[Any, ...], emit: Emit) -> Any:
        handlers = {"ping": self.ping, "enumerate": self.enumerate, "capture": self.capture, "reset": self.reset}
        if op not in handlers:
            raise CameraError(f"camera process: unknown request {op!r}")
        return handlers[op](*args, emit=emit)

    def ping(self, emit: Emit) -> bool:
        return True

    def _devices(self) -> dict[str, Any]:
        serial_key = self.rs.camera_info.serial_number
        return {str(device.get_info(serial_key)): device for device in self.context.query_devices()}

    def _complete(self, device: Any) -> bool:
        sensors = list(device.query_sensors())
        return any(s.is_depth_sensor() for s in sensors) and any(s.is_color_sensor() for s in sensors)

    def enumerate(self, emit: Emit) -> list[tuple[DeviceInfo, bool]]:
        """Every listed device with whether all its sensors (depth and colour) are there."""
        return [(device_info(self.rs, device), self._complete(device)) for device in self._devices().values()]

    def reset(self, serial: str, emit: Emit) -> None:
        device = self._devices().get(serial)
        if device is None:
            raise CameraUnavailableError(serial, "not connected: cannot reset")
        try:
            device.hardware_reset()
        except RuntimeError as error:
            raise map_sdk_error(serial, error, "hardware_reset") from error

    def capture(
        self,
        group: CaptureGroup,
        frames: int,
        profile: StreamProfile,
        warmup_frames: int,
        frame_timeout_s: float,
        emit: Emit,
    ) -> None:
        """Start the group's pipelines one at a time, take ``warmup_frames`` then ``frames`` framesets
        round robin, report each camera's result, and stop every pipeline one at a time."""
        streaming: list[_Streaming] = []
        try:
            devices = self._devices()
            for serial, role in zip(group.serials, group.roles, strict=True):
                started = self._start_one(serial, devices, profile, role, emit)
                if started is not None:
                    streaming.append(started)
            self._burst(streaming, frames, warmup_frames, frame_timeout_s, profile, emit)
        finally:
            for stream in streaming:
                # stopping a pipeline whose camera was unplugged raises; the camera is already reported
                with contextlib.suppress(RuntimeError):
                    stream.pipeline.stop()
                emit("stopped", stream.serial, None, None)

    def _start_one(
        self, serial: str, devices: dict[str, Any], profile: StreamProfile, role: SyncRole, emit: Emit
    ) -> _Streaming | None:
        device = devices.get(serial)
        if device is None:
            emit("result", serial, CameraUnavailableError(serial, "not connected"), None)
            return None
        try:
            self._configure(serial, device, profile, role)
            config = self.rs.config()
            config.enable_device(serial)
            config.enable_stream(
                self.rs.stream.depth, profile.depth_width, profile.depth_height, self.rs.format.z16, profile.fps
            )
            config.enable_stream(
                self.rs.stream.color, profile.color_width, profile.color_height, self.rs.format.rgb8, profile.fps
            )
            pipeline = self.rs.pipeline(self.context)
            pipeline_profile = pipeline.start(config)
        except CameraDeviceError as error:
            emit("result", serial, error, None)
            return None
        except RuntimeError as error:
            emit("result", serial, map_sdk_error(serial, error, "start"), None)
            return None
        emit("started", serial, None, None)
        return _Streaming(serial, device, pipeline, pipeline_profile)

    def _configure(self, serial: str, device: Any, profile: StreamProfile, role: SyncRole) -> None:
        option = self.rs.option
        sensor = device.first_depth_sensor()
        self._set(sensor, option.depth_units, profile.depth_units_m)
        if profile.visual_preset is not None:
            preset = getattr(self.rs.rs400_visual_preset, profile.visual_preset, None)
            if preset is None:
                raise CameraConfigError(serial, f"unknown visual preset {profile.visual_preset!r}")
            self._set(sensor, option.visual_preset, float(int(preset)))
        self._set(sensor, option.emitter_enabled, 1.0 if profile.emitter else 0.0)
        if not self._set(sensor, option.inter_cam_sync_mode, SYNC_MODE_VALUES[role]) and role != SyncRole.DEFAULT:
            raise CameraConfigError(serial, "hardware sync requested, but the camera has no inter_cam_sync_mode")

    @staticmethod
    def _set(sensor: Any, option: Any, value: float) -> bool:
        if not sensor.supports(option):
            return False
        sensor.set_option(option, value)
        return True

    def _burst(
        self,
        streaming: list[_Streaming],
        frames: int,
        warmup_frames: int,
        frame_timeout_s: float,
        profile: StreamProfile,
        emit: Emit,
    ) -> None:
        active = list(streaming)
        timeout_ms = round(frame_timeout_s * MS_PER_S)
        for step in range(warmup_frames + frames):
            for stream in list(active):
                kept = max(0, step - warmup_frames)
                try:
                    received, frameset = stream.pipeline.try_wait_for_frames(timeout_ms)
                except RuntimeError as error:
                    emit("result", stream.serial, map_sdk_error(stream.serial, error, "frames"), None)
                    active.remove(stream)
                    continue
                if not received:
                    emit("result", stream.serial, self._no_frame(stream.serial, kept, frames, frame_timeout_s), None)
                    active.remove(stream)
                    continue
                if step >= warmup_frames:
                    stream.depth.add(frameset.get_depth_frame())
                    color = frameset.get_color_frame()
                    if color:
                        stream.color.add(color)
                emit("tick", stream.serial, None, None)
        for stream in active:
            emit("result", stream.serial, self._recording(stream, profile), self._stats(stream))

    def _no_frame(self, serial: str, kept: int, frames: int, timeout_s: float) -> CameraDeviceError:
        if serial not in self._devices():
            return CameraUnavailableError(serial, f"unplugged during the burst ({kept} of {frames} frames)")
        return FrameTimeoutError(serial, f"no frame within {timeout_s:g} s ({kept} of {frames} frames)")

    def _recording(self, stream: _Streaming, profile: StreamProfile) -> Recording:
        depth_profile = stream.profile.get_stream(self.rs.stream.depth)
        color_profile = stream.profile.get_stream(self.rs.stream.color)
        return Recording(
            device=device_info(self.rs, stream.device),
            depth_scale=float(stream.device.first_depth_sensor().as_depth_sensor().get_depth_scale()),
            depth_intrinsics=intrinsics_of(depth_profile),
            depth=stream.depth.frames(profile.fps),
            color_intrinsics=intrinsics_of(color_profile),
            color=stream.color.frames(profile.fps),
            color_from_depth=extrinsic(depth_profile, color_profile),
        )

    def _stats(self, stream: _Streaming) -> BurstStats:
        sensor = stream.device.first_depth_sensor()
        temperature = None
        for name in ("asic_temperature", "projector_temperature"):
            option = getattr(self.rs.option, name, None)
            if option is not None and sensor.supports(option):
                temperature = float(sensor.get_option(option))
                break
        return BurstStats(stream.depth.gaps(), temperature, self._wall_clock())


def serve(connection: Connection, rs_loader: Callable[[], Any]) -> None:
    """The camera process's loop: ``(id, op, args)`` requests in; ``(id, "event", kind, serial,
    payload, stats)`` progress and one ``(id, "done", value)`` or ``(id, "failed", error)`` out."""
    try:
        server = CameraServer(rs_loader())
    except Exception as error:  # e.g. pyrealsense2 missing: tell the supervisor instead of dying mute
        connection.send((0, "failed", CameraError(f"camera process cannot load the SDK: {error!r}")))
        return
    connection.send((0, READY, None))
    while True:
        try:
            request_id, op, args = connection.recv()
        except (EOFError, OSError):
            return  # the API process went away
        if op == "exit":
            connection.send((request_id, "done", None))
            return

        def emit(*event: Any, request_id: int = request_id) -> None:
            connection.send((request_id, "event", *event))

        try:
            connection.send((request_id, "done", server.handle(op, args, emit)))
        except CameraError as error:
            connection.send((request_id, "failed", error))
        except Exception as error:  # a bug or an unexpected SDK error must not end the loop
            connection.send((request_id, "failed", CameraError(f"{op}: {type(error).__name__}: {error}")))


# --------------------------------------------------------------------------------------------
# Supervision (API process)


class Supervisor:
    """Owns the camera process: starts it (spawn), sends requests, times out every reply, kills it
    when it crashes or hangs, and starts a new one on the next request."""

    def __init__(
        self,
        rs_loader: Callable[[], Any],
        timing: LiveTiming,
        target: Callable[[Connection, Callable[[], Any]], None] = serve,
    ) -> None:
        self._rs_loader = rs_loader
        self._timing = timing
        self._target = target
        self._context = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
        self._process: Any = None
        self._connection: Connection | None = None
        self._lock = threading.RLock()
        self._request_id = 0
        self.starts = 0
        self.failures: list[str] = []

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def request(self, op: str, *args: Any, timeout_s: float) -> Any:
        """Send one request and return its value; raises its CameraError, or CameraProcessDownError."""
        for event in self.stream(op, *args, timeout_s=timeout_s):
            if event[0] == "done":
                return event[1]
        return None

    def stream(self, op: str, *args: Any, timeout_s: float) -> Iterator[tuple[Any, ...]]:
        """Send one request and yield its events, then ``("done", value)``. ``timeout_s`` bounds
        every silence of the process, not the whole request."""
        with self._lock:
            self._ensure_started()
            self._request_id += 1
            request_id = self._request_id
            assert self._connection is not None
            self._connection.send((request_id, op, args))
            while True:
                kind, *payload = self._receive(request_id, timeout_s, op)
                if kind == "event":
                    yield tuple(payload)
                elif kind == "done":
                    yield ("done", payload[0])
                    return
                else:
                    raise payload[0]

    def check(self) -> bool:
        """The watchdog's probe: ping an idle running process and replace it if it does not answer.
        Returns False when the process had to be (or could not be) restarted."""
        if not self._lock.acquire(blocking=False):
            return True  # a request is running; it has its own timeouts
        try:
            if self._process is None:
                return True  # nothing started yet, nothing to watch
            starts = self.starts
            try:
                self.request("ping", timeout_s=self._timing.enumerate_timeout_s)  # a dead process is replaced here
            except CameraProcessDownError:
                try:
                    self._ensure_started()
                except CameraProcessDownError:
                    return False
            return self.starts == starts
        finally:
            self._lock.release()

    def close(self) -> None:
        """Ask the process to exit, kill it if it does not; idempotent."""
        with self._lock:
            if self._process is None:
                return
            if self._process.is_alive() and self._connection is not None:
                try:
                    self._connection.send((0, "exit", ()))
                    self._process.join(self._timing.stop_timeout_s)
                except (OSError, ValueError):
                    pass  # the pipe is already gone
            self._kill()

    def _ensure_started(self) -> None:
        if self.alive():
            return
        if self._process is not None:
            self._kill()
        parent, child = self._context.Pipe()
        process = self._context.Process(
            target=self._target, args=(child, self._rs_loader), daemon=True, name="realsense-camera-process"
        )
        process.start()
        child.close()
        self._process, self._connection = process, parent
        self.starts += 1
        kind, *payload = self._receive(0, self._timing.process_start_timeout_s, "start")
        if kind != READY:
            reason = str(payload[0]) if payload else f"unexpected first message {kind!r}"
            self._fail(reason)

    def _receive(self, request_id: int, timeout_s: float, what: str) -> list[Any]:
        assert self._connection is not None
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._connection.poll(remaining):
                self._fail(f"the camera process did not answer {what!r} within {timeout_s:g} s (hung)")
            try:
                message = self._connection.recv()
            except (EOFError, OSError):
                self._process.join(self._timing.kill_grace_s)
                self._fail(f"the camera process crashed during {what!r} (exit code {self._process.exitcode})")
            if message[0] == request_id:
                return list(message[1:])
            # otherwise a late message of a request abandoned earlier: skip it

    def _fail(self, reason: str) -> None:
        self._kill()
        self.failures.append(reason)
        raise CameraProcessDownError(reason)

    def _kill(self) -> None:
        process, connection = self._process, self._connection
        self._process, self._connection = None, None
        if connection is not None:
            connection.close()
        if process is not None:
            if process.is_alive():
                process.terminate()
                process.join(self._timing.kill_grace_s)
            if process.is_alive():
                process.kill()
                process.join(self._timing.kill_grace_s)


class Watchdog:
    """Probes the camera process every ``interval_s`` from a daemon thread (see Supervisor.check)."""

    def __init__(self, supervisor: Supervisor, interval_s: float, on_restart: Callable[[], None] | None = None):
        self._supervisor = supervisor
        self._interval_s = interval_s
        self._on_restart = on_restart
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            if not self._supervisor.check() and self._on_restart is not None:
                self._on_restart()


# --------------------------------------------------------------------------------------------
# The backend


@dataclass(frozen=True, slots=True)
class _CameraStats:
    last_frame_time_s: float | None = None
    dropped_frames: int = 0
    temperature_c: float | None = None
    failure: str = ""


class LiveBackend:
    """The booth's cameras, live. ``booth`` names them by row; ``settings`` default to booth.toml
    ``[capture]``; ``rs_loader`` returns the SDK module inside the camera process (a fake in tests);
    ``clock`` is monotonic seconds for the reset cap and replug settling; ``watchdog_interval_s``
    starts a watchdog thread on open (None: the supervisor checks on every call only)."""

    name = "live"

    def __init__(
        self,
        booth: BoothConfig,
        settings: CaptureSettings | None = None,
        rs_loader: Callable[[], Any] = load_pyrealsense2,
        timing: LiveTiming | None = None,
        clock: Callable[[], float] = time.monotonic,
        watchdog_interval_s: float | None = None,
    ) -> None:
        self._booth = booth
        self._settings = settings or capture_settings(booth)
        self._timing = timing or LiveTiming(frame_timeout_s=self._settings.frame_timeout_s)
        self.supervisor = Supervisor(rs_loader, self._timing)
        self._tracker = DeviceTracker(self._timing.replug_settle_s, clock)
        self._resets = ResetPolicy(self._settings.max_resets_per_day, clock)
        self._watchdog_interval_s = watchdog_interval_s
        self._watchdog: Watchdog | None = None
        self._profile = self._settings.profile
        self._open = False
        self._listed: dict[str, tuple[DeviceInfo, bool]] = {}
        self._stats: dict[str, _CameraStats] = {}
        self._busy: set[str] = set()

    @property
    def booth(self) -> BoothConfig:
        return self._booth

    @property
    def resets(self) -> ResetPolicy:
        return self._resets

    def _enumerate(self) -> dict[str, tuple[DeviceInfo, bool]]:
        try:
            listed = self.supervisor.request("enumerate", timeout_s=self._timing.enumerate_timeout_s)
        except CameraProcessDownError as error:
            raise CameraError(f"live backend: cannot list cameras: {error}") from error
        self._listed = {info.serial: (info, complete) for info, complete in listed}
        self._tracker.update({serial: complete for serial, (_, complete) in self._listed.items()})
        return self._listed

    def _order(self, serials: Sequence[str]) -> list[str]:
        known = [serial for serial in self._booth.serials if serial in serials]
        return known + sorted(set(serials) - set(known))

    def list_devices(self) -> tuple[DeviceInfo, ...]:
        listed = self._enumerate()
        return tuple(listed[serial][0] for serial in self._order(list(listed)))

    def device_map(self) -> DeviceMap:
        """Connected cameras against booth.toml: positions, missing and unknown serials."""
        return map_devices(self._booth, list(self._enumerate()))

    def open(self, profile: StreamProfile | None = None) -> None:
        self._profile = profile or self._settings.profile
        self._enumerate()  # starts the camera process and proves the SDK answers
        self._open = True
        if self._watchdog_interval_s is not None and self._watchdog is None:
            self._watchdog = Watchdog(self.supervisor, self._watchdog_interval_s)
            self._watchdog.start()

    def close(self) -> None:
        self._open = False
        if self._watchdog is not None:
            self._watchdog.stop()
            self._watchdog = None
        self.supervisor.close()

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        if not self._open:
            raise CameraError("live backend: capture before open() (or after close())")
        if frames < 1:
            raise CameraError(f"live backend: a burst needs at least one frame, not {frames}")
        self._enumerate()
        targets = tuple(serials) if serials is not None else self._booth.serials
        return Burst("live", self._results(targets, frames))

    def _results(self, targets: Sequence[str], frames: int) -> Iterator[CameraResult]:
        ready = []
        for serial in targets:
            if serial not in self._booth.serials:
                yield self._failed(CameraUnavailableError(serial, "not in booth.toml"))
            elif not self._tracker.usable(serial):
                yield self._failed(CameraUnavailableError(serial, self._tracker.why_not(serial)))
            else:
                ready.append(serial)
        for group in plan_groups(ready, self._settings.group_size, self._settings.hardware_sync):
            yield from self._capture_group(group, frames)

    def _capture_group(self, group: CaptureGroup, frames: int) -> Iterator[CameraResult]:
        failed: list[CameraDeviceError] = []
        pending = list(group.serials)
        self._busy = set(group.serials)
        arguments = (group, frames, self._profile, self._settings.warmup_frames, self._timing.frame_timeout_s)
        try:
            for event in self.supervisor.stream("capture", *arguments, timeout_s=self._timing.message_timeout_s):
                if event[0] != "result":
                    continue
                _, serial, outcome, stats = event
                pending.remove(serial)
                if isinstance(outcome, Recording):
                    yield self._delivered(serial, outcome, stats)
                else:
                    failed.append(outcome)  # resets wait until the camera process is free again
        except CameraProcessDownError as error:
            failed += [CameraProcessError(s, f"{error}; the camera process is restarted") for s in pending]
        except CameraError as error:
            failed += [CameraDeviceError(s, f"capture failed: {error}") for s in pending]
        finally:
            self._busy = set()
        for error in failed:
            yield self._failed(self._maybe_reset(error))

    def _delivered(self, serial: str, recording: Recording, stats: BurstStats) -> CameraResult:
        previous = self._stats.get(serial, _CameraStats())
        self._stats[serial] = _CameraStats(
            stats.last_frame_time_s, previous.dropped_frames + stats.dropped_frames, stats.temperature_c
        )
        self._resets.succeeded(serial)
        return CameraResult(serial, recording=recording)

    def _failed(self, error: CameraDeviceError) -> CameraResult:
        previous = self._stats.get(error.serial, _CameraStats())
        self._stats[error.serial] = replace(previous, failure=error.message)
        return CameraResult(error.serial, error=error)

    def _maybe_reset(self, error: CameraDeviceError) -> CameraDeviceError:
        serial = error.serial
        try:
            listed = serial in self._enumerate()
        except CameraError:
            listed = False
        if not reset_worthy(error, listed) or not self._resets.claim(serial):
            return error
        try:
            self.supervisor.request("reset", serial, timeout_s=self._timing.enumerate_timeout_s)
        except (CameraProcessDownError, CameraError) as reset_error:
            note = f"; hardware reset failed: {reset_error}"
        else:
            self._tracker.forget(serial)
            note = "; hardware reset issued: it is used again once it has re-enumerated"
        amended = type(error)(serial, error.message + note)
        amended.__cause__ = error.__cause__ or error
        return amended

    def health(self) -> dict[str, CameraHealth]:
        try:
            listed = self._enumerate()
            unreachable = ""
        except CameraError as error:
            listed, unreachable = {}, str(error)
        serials = self._order(list(set(self._booth.serials) | set(listed)))
        return {serial: self._health_of(serial, serial in listed, unreachable) for serial in serials}

    def _health_of(self, serial: str, connected: bool, unreachable: str) -> CameraHealth:
        stats = self._stats.get(serial, _CameraStats())
        if unreachable:
            state, detail = CameraState.FAILED, unreachable
        elif not connected or not self._tracker.usable(serial):
            state, detail = CameraState.DISCONNECTED, self._tracker.why_not(serial)
        elif not self._open:
            state, detail = CameraState.CLOSED, ""
        elif serial in self._busy:
            state, detail = CameraState.CAPTURING, ""
        elif stats.failure:
            state, detail = CameraState.FAILED, stats.failure
        else:
            state, detail = CameraState.READY, ""
        if serial not in self._booth.serials:
            detail = (detail + "; " if detail else "") + "not in booth.toml"
        return CameraHealth(
            serial, state, connected, stats.last_frame_time_s, stats.dropped_frames, stats.temperature_c, detail
        )

"""The camera interface: one runtime-checkable Protocol that the live, playback and virtual backends meet.

A backend is a booth of cameras. It lists its devices, opens with a :class:`StreamProfile`,
captures a burst of K frames on every camera (or some) as :class:`~cameras.recording.Recording`
objects, so a capture writes with the existing writers and calibrates as it is, gives each
camera's latest frame for previews (the live booth's newest streamed frame, a simulator's last
captured one), reports each camera's :class:`CameraHealth`, and closes (idempotently).
``capture(height, ...)`` names the cube height the operator placed the cube at: the simulators
serve the next unused capture of that height, the live booth ignores it (the cube is physically
there).

Per-camera failures are data, not exceptions: a burst yields one :class:`CameraResult` per camera,
holding a Recording or a :class:`~cameras.errors.CameraDeviceError` naming the camera, so one bad
camera never hides the other eleven.

The simulators (playback and virtual booth) share :class:`SimulatedBooth`, including fault
injection (:class:`Fault`): a real, documented feature of those backends, not a test mock.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibration.rgbd import RGBDFrame
from cameras.booth_config import BoothConfig
from cameras.errors import (
    BoothConfigError,
    CameraDeviceError,
    CameraError,
    CameraUnavailableError,
    FrameTimeoutError,
    HeightUnavailableError,
)
from cameras.recording import DeviceInfo, Recording, StreamFrames

MAX_BURST_FRAMES = 300  # 10 s at 30 fps: a still cube needs a few frames, more is a typo
MAX_GROUP_SIZE = 12  # one booth; more cameras than that never stream on one host anyway
MAX_DEPTH_UNITS_M = 0.01  # D4xx accept up to 10 mm per unit (coarser is useless at booth range)
USB_CONTROLLER_MB_S = 300.0  # what one USB 3 host controller sustains for video (see cameras.live.plan)
WARMUP_FRAMES = 30  # frames after a start that never count, unless the exposure metadata converged sooner
SIMULATED_FRAME_TIMEOUT_S = 2.0  # what a simulated frame timeout reports; nothing actually waits


class CameraState(StrEnum):
    """What a camera is doing, as its health reports it."""

    CLOSED = "closed"  # the backend is not open
    READY = "ready"  # connected, open, ready to capture (a live camera: streaming, exposure settled)
    STARTING = "starting"  # a live camera starting its stream or settling its auto-exposure
    CAPTURING = "capturing"  # a burst is in progress
    DISCONNECTED = "disconnected"  # not enumerated: unplugged, missing, or not back yet after a reset
    FAILED = "failed"  # connected, but its last burst failed


@dataclass(frozen=True, slots=True)
class StreamProfile:
    """How to stream: depth and colour resolution (pixels), rate (frames per second), depth units
    (metres per z16 unit), the D4xx visual preset by name (``"high_accuracy"``, ...; None leaves the
    device's own) and whether the IR emitter is on."""

    depth_width: int = 848
    depth_height: int = 480
    color_width: int = 848
    color_height: int = 480
    fps: int = 30
    depth_units_m: float = 0.001
    visual_preset: str | None = None
    emitter: bool = True

    def __post_init__(self) -> None:
        sizes = (self.depth_width, self.depth_height, self.color_width, self.color_height, self.fps)
        if min(sizes) <= 0:
            raise CameraError(f"stream profile: sizes and fps must be > 0, got {sizes}")
        if not 0 < self.depth_units_m <= MAX_DEPTH_UNITS_M:
            raise CameraError(f"stream profile: depth_units_m={self.depth_units_m} is outside (0, {MAX_DEPTH_UNITS_M}]")

    def mismatch(self, recording: Recording) -> str | None:
        """Why ``recording`` was not streamed with this profile (resolutions), or None."""
        wanted = [("depth", self.depth_width, self.depth_height, recording.depth_intrinsics)]
        if recording.color_intrinsics is not None:
            wanted.append(("colour", self.color_width, self.color_height, recording.color_intrinsics))
        for stream, width, height, intrinsics in wanted:
            if (intrinsics.width, intrinsics.height) != (width, height):
                return f"{stream} is {intrinsics.width}x{intrinsics.height}, the profile asks for {width}x{height}"
        return None


@dataclass(frozen=True, slots=True)
class CameraHealth:
    """A snapshot of one camera: ``last_frame_time_s`` is wall-clock time (s since the epoch) of its
    last delivered frame, ``dropped_frames`` counts frame-number gaps seen in its bursts so far,
    ``temperature_c`` the projector/ASIC temperature in degrees Celsius where the device reports it;
    ``detail`` says what is wrong and ``action`` what to do about it (empty when nothing is)."""

    serial: str
    state: CameraState
    connected: bool
    last_frame_time_s: float | None = None
    dropped_frames: int = 0
    temperature_c: float | None = None
    detail: str = ""
    action: str = ""


@dataclass(frozen=True, slots=True, eq=False)
class CameraResult:
    """One camera's part of a burst: its recording, or the error that names it."""

    serial: str
    recording: Recording | None = None
    error: CameraDeviceError | None = None

    def __post_init__(self) -> None:
        if (self.recording is None) == (self.error is None):
            raise ValueError("a camera result holds exactly one of a recording and an error")


@dataclass(frozen=True, slots=True, eq=False)
class Burst:
    """A capture in progress: ``source`` says what is served (``"h01-c2"`` for the simulators,
    ``"live"``), ``results`` yields one CameraResult per requested camera as each is ready."""

    source: str
    results: Iterator[CameraResult]


@runtime_checkable
class CameraBackend(Protocol):
    """A booth of cameras: live RealSense devices, a recording set, or the virtual booth."""

    @property
    def name(self) -> str:
        """``"live"``, ``"playback"`` or ``"virtual"``."""
        ...

    @property
    def booth(self) -> BoothConfig:
        """The booth's cameras by row (its booth.toml)."""
        ...

    def list_devices(self) -> tuple[DeviceInfo, ...]:
        """Every camera connected now (serial, name, firmware, USB type), in booth order, unknown ones last."""
        ...

    def open(self, profile: StreamProfile | None = None) -> None:
        """Get ready to capture with ``profile`` (None: the backend's own); raises CameraError if it cannot."""
        ...

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        """Start a burst of ``frames`` frames per camera with the cube at height index ``height``
        (1 = h01) on ``serials`` (None: every booth camera). Raises CameraError only for a request
        no camera can serve (not open, no such height); per-camera failures arrive as results."""
        ...

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        """The camera's newest frame for a preview (in memory only), None when it has none yet;
        never starts or stops a camera. Raises CameraError when the backend is not open."""
        ...

    def health(self) -> dict[str, CameraHealth]:
        """A health snapshot per camera (booth cameras and any unknown connected ones)."""
        ...

    def close(self) -> None:
        """Release every device and worker; calling it again does nothing."""
        ...


@runtime_checkable
class Camera(Protocol):
    """One camera of a backend, for code that drives a single device (e.g. the hardware suite)."""

    @property
    def serial(self) -> str: ...

    def capture(self, height: int, frames: int) -> Recording:
        """A burst from this camera alone; raises its CameraDeviceError."""
        ...

    def health(self) -> CameraHealth: ...


_BACKEND_MEMBERS = ("name", "booth", "list_devices", "open", "capture", "latest_frame", "health", "close")


def register_backend(backend: object) -> CameraBackend:
    """Check once, where a backend is taken into use, that it meets the CameraBackend Protocol."""
    if not isinstance(backend, CameraBackend):
        missing = [member for member in _BACKEND_MEMBERS if not hasattr(backend, member)]
        raise TypeError(f"{type(backend).__name__} is not a CameraBackend: it lacks {', '.join(missing)}")
    return backend


@dataclass(frozen=True, slots=True)
class BoothCamera:
    """The :class:`Camera` view of one serial of a backend."""

    backend: CameraBackend
    serial: str

    def capture(self, height: int, frames: int) -> Recording:
        for result in self.backend.capture(height, frames, [self.serial]).results:
            if result.error is not None:
                raise result.error
            if result.recording is not None:
                return result.recording
        raise CameraUnavailableError(self.serial, "the backend returned no result for this camera")

    def health(self) -> CameraHealth:
        health = self.backend.health()
        if self.serial not in health:
            return CameraHealth(self.serial, CameraState.DISCONNECTED, connected=False, detail="unknown to the backend")
        return health[self.serial]


# --------------------------------------------------------------------------------------------
# booth.toml [capture]


@dataclass(frozen=True, slots=True)
class CaptureSettings:
    """booth.toml ``[capture]``: burst length (frames), hardware sync (one master), the frame
    timeout (s), frames after a start that never count while auto-exposure settles (fewer when the
    exposure metadata shows it converged), the daily cap of hardware resets per camera, the stream
    profile, the bandwidth one USB controller carries (MB/s), the largest group started together
    where a controller cannot carry all its cameras streaming (None: as many as fit), and whether a
    capture checks that the cube stayed still."""

    frames: int = 4
    group_size: int | None = None
    hardware_sync: bool = False
    frame_timeout_s: float = 2.0
    warmup_frames: int = WARMUP_FRAMES
    max_resets_per_day: int = 3
    profile: StreamProfile = field(default_factory=StreamProfile)
    usb_controller_mb_s: float = USB_CONTROLLER_MB_S
    stillness_check: bool = True


class _CaptureModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    frames: int = Field(4, ge=1, le=MAX_BURST_FRAMES)
    group_size: int | None = Field(None, ge=1, le=MAX_GROUP_SIZE)
    hardware_sync: bool = False
    frame_timeout_s: float = Field(2.0, gt=0, le=60)  # longer hides an unplugged camera from the operator
    warmup_frames: int = Field(WARMUP_FRAMES, ge=0, le=MAX_BURST_FRAMES)  # 1 s at 30 fps: auto-exposure settles
    usb_controller_mb_s: float = Field(USB_CONTROLLER_MB_S, gt=0, le=5000)
    stillness_check: bool = True
    max_resets_per_day: int = Field(3, ge=0, le=100)
    depth_width: int = Field(848, gt=0)
    depth_height: int = Field(480, gt=0)
    color_width: int = Field(848, gt=0)
    color_height: int = Field(480, gt=0)
    fps: int = Field(30, gt=0)
    depth_units_m: float = Field(0.001, gt=0, le=MAX_DEPTH_UNITS_M)
    visual_preset: str | None = None
    emitter: bool = True


def capture_settings(booth: BoothConfig) -> CaptureSettings:
    """Validate booth.toml's ``[capture]`` table; an unknown or invalid key is named."""
    try:
        model = _CaptureModel.model_validate(dict(booth.capture))
    except ValidationError as error:
        first = error.errors()[0]
        key = ".".join(str(part) for part in first["loc"])
        message = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise BoothConfigError(f"booth.toml: capture.{key}: {message}") from error
    profile = StreamProfile(
        model.depth_width,
        model.depth_height,
        model.color_width,
        model.color_height,
        model.fps,
        model.depth_units_m,
        model.visual_preset,
        model.emitter,
    )
    return CaptureSettings(
        model.frames,
        model.group_size,
        model.hardware_sync,
        model.frame_timeout_s,
        model.warmup_frames,
        model.max_resets_per_day,
        profile,
        model.usb_controller_mb_s,
        model.stillness_check,
    )


# --------------------------------------------------------------------------------------------
# Simulator support: fault injection and the state shared by the playback and virtual backends


class FaultKind(StrEnum):
    """A fault the simulators inject into one camera."""

    VANISH = "vanish"  # delivers ``after_frames`` frames of the burst, then is unplugged
    TIMEOUT = "timeout"  # stays connected but delivers no frame after ``after_frames`` frames
    MISSING = "missing"  # not enumerated at all


@dataclass(frozen=True, slots=True)
class Fault:
    """Inject ``kind`` into camera ``serial`` from the ``at_capture``-th burst (counted from 1 over
    the backend's life) until burst ``until_capture`` starts (None: for good). A vanished camera is
    absent from ``list_devices`` and unhealthy after its burst until then: that models a replug."""

    serial: str
    kind: FaultKind
    at_capture: int = 1
    until_capture: int | None = None
    after_frames: int = 0

    def __post_init__(self) -> None:
        if self.at_capture < 1 or self.after_frames < 0:
            raise ValueError("fault: at_capture must be >= 1 and after_frames >= 0")
        if self.until_capture is not None and self.until_capture <= self.at_capture:
            raise ValueError("fault: until_capture must come after at_capture")

    def active(self, capture: int) -> bool:
        """Whether the fault applies during burst number ``capture``."""
        return self.at_capture <= capture and (self.until_capture is None or capture < self.until_capture)


def trim_recording(recording: Recording, frames: int) -> Recording:
    """The first ``frames`` depth and colour frames of a recording (all of them if it holds fewer)."""

    def first(stream: StreamFrames) -> StreamFrames:
        return dataclasses.replace(
            stream,
            images=stream.images[:frames],
            timestamps_ms=stream.timestamps_ms[:frames],
            frame_numbers=stream.frame_numbers[:frames],
        )

    return dataclasses.replace(
        recording, depth=first(recording.depth), color=first(recording.color) if recording.color else None
    )


class SimulatedBooth:
    """What the playback and virtual backends share: open state, the next capture per height,
    fault injection and health. Subclasses say which devices exist, which captures each height has
    and how a capture's recordings are produced.

    Simulated faults report at once: a simulated frame timeout returns without waiting.
    """

    name = "simulated"

    def __init__(self, booth: BoothConfig, faults: Sequence[Fault] = (), clock: Callable[[], float] = time.time):
        self._booth = booth
        self._faults = tuple(faults)
        self._clock = clock
        self._profile: StreamProfile | None = None
        self._open = False
        self._bursts = 0  # bursts started so far; fault windows count them
        self._used: dict[int, int] = {}  # height -> captures of it served so far
        self._last_frame_s: dict[str, float] = {}
        self._latest: dict[str, RGBDFrame] = {}  # serial -> middle frame of its last recording, for previews
        self._failed: dict[str, str] = {}  # serial -> why its last burst failed

    # -- what subclasses provide -------------------------------------------------------------

    def _devices(self) -> dict[str, DeviceInfo]:
        raise NotImplementedError

    def _captures_of(self, height: int) -> tuple[str, ...]:
        raise NotImplementedError

    def _produce(
        self, source: str, serials: Sequence[str], frames: int, burst: int
    ) -> Iterator[tuple[str, Recording | CameraDeviceError]]:
        """Each camera's recording of capture ``source`` (or its error) in burst number ``burst``."""
        raise NotImplementedError

    def _check_profile(self, profile: StreamProfile) -> None:
        """Raise CameraError when the simulated booth cannot stream ``profile``."""

    def _release(self) -> None:
        """Free workers; called by close()."""

    # -- the CameraBackend protocol ---------------------------------------------------------

    @property
    def booth(self) -> BoothConfig:
        return self._booth

    def list_devices(self) -> tuple[DeviceInfo, ...]:
        devices = self._devices()
        return tuple(devices[serial] for serial in self._ordered(devices) if not self._gone(serial))

    def open(self, profile: StreamProfile | None = None) -> None:
        if profile is not None:
            self._check_profile(profile)
        self._profile = profile
        self._open = True

    def close(self) -> None:
        self._open = False
        self._release()

    def health(self) -> dict[str, CameraHealth]:
        return {serial: self._health_of(serial) for serial in self._ordered(self._devices())}

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        """The middle frame of the camera's last captured recording (a simulated booth streams nothing)."""
        if not self._open:
            raise CameraError(f"{self.name} backend: preview before open() (or after close())")
        return self._latest.get(serial)

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        if not self._open:
            raise CameraError(f"{self.name} backend: capture before open() (or after close())")
        if frames < 1:
            raise CameraError(f"{self.name} backend: a burst needs at least one frame, not {frames}")
        captures = self._captures_of(height)
        if not captures:
            raise HeightUnavailableError(height, f"{self.name} backend: no captures of height {height} "
                                         f"(h{height:02d}-c<K>)")
        used = self._used.get(height, 0)
        if used >= len(captures):
            raise HeightUnavailableError(height, f"{self.name} backend: all {len(captures)} captures of height "
                                         f"{height} are used")
        self._used[height] = used + 1
        self._bursts += 1
        targets = tuple(serials) if serials is not None else self._booth.serials
        return Burst(captures[used], self._results(captures[used], targets, frames, self._bursts))

    # -- internals ---------------------------------------------------------------------------

    def _ordered(self, devices: Mapping[str, DeviceInfo]) -> list[str]:
        known = [serial for serial in self._booth.serials if serial in devices]
        return known + sorted(set(devices) - set(known))

    def _fault(self, serial: str, burst: int) -> Fault | None:
        return next((f for f in self._faults if f.serial == serial and f.active(burst)), None)

    def _gone(self, serial: str) -> bool:
        """Not enumerated now: missing for the next burst, or vanished in the last one (until replugged)."""
        missing = self._fault(serial, self._bursts + 1)
        vanished = self._fault(serial, self._bursts)
        return (missing is not None and missing.kind == FaultKind.MISSING) or (
            vanished is not None and vanished.kind == FaultKind.VANISH
        )

    def _health_of(self, serial: str) -> CameraHealth:
        connected = not self._gone(serial)
        if not connected:
            state = CameraState.DISCONNECTED
        elif not self._open:
            state = CameraState.CLOSED
        else:
            state = CameraState.FAILED if serial in self._failed else CameraState.READY
        return CameraHealth(
            serial, state, connected, self._last_frame_s.get(serial), detail=self._failed.get(serial, "")
        )

    def _refusal(self, serial: str, frames: int, burst: int) -> CameraDeviceError | None:
        """The error a faulted, unknown or absent camera gives instead of a burst, or None."""
        if serial not in self._devices():
            return CameraUnavailableError(serial, f"not in this {self.name} booth")
        fault = self._fault(serial, burst)
        if fault is None:
            return None
        if fault.kind == FaultKind.MISSING or (fault.kind == FaultKind.VANISH and fault.at_capture < burst):
            return CameraUnavailableError(serial, "not connected (simulated)")
        delivered = min(fault.after_frames, frames)
        if fault.kind == FaultKind.VANISH:
            return CameraUnavailableError(
                serial, f"disconnected after {delivered} of {frames} frames (simulated unplug)"
            )
        return FrameTimeoutError(
            serial, f"no frame within {SIMULATED_FRAME_TIMEOUT_S} s after {delivered} of {frames} frames (simulated)"
        )

    def _results(self, source: str, serials: Sequence[str], frames: int, burst: int) -> Iterator[CameraResult]:
        healthy = []
        for serial in serials:
            refusal = self._refusal(serial, frames, burst)
            if refusal is None:
                healthy.append(serial)
            else:
                yield self._record(CameraResult(serial, error=refusal))
        for serial, outcome in self._produce(source, healthy, frames, burst):
            if isinstance(outcome, CameraDeviceError):
                yield self._record(CameraResult(serial, error=outcome))
                continue
            mismatch = self._profile.mismatch(outcome) if self._profile is not None else None
            if mismatch is not None:
                yield self._record(CameraResult(serial, error=CameraDeviceError(serial, f"{source}: {mismatch}")))
            else:
                yield self._record(CameraResult(serial, recording=trim_recording(outcome, frames)))

    def _record(self, result: CameraResult) -> CameraResult:
        if result.error is not None:
            self._failed[result.serial] = result.error.message
        else:
            self._failed.pop(result.serial, None)
            self._last_frame_s[result.serial] = self._clock()
            if result.recording is not None and (frames := result.recording.frames()):
                self._latest[result.serial] = frames[len(frames) // 2]
        return result

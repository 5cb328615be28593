"""The camera process: every pyrealsense2 call of the live backend happens here.

:class:`CameraServer` lists the devices (each one guarded: a device that raises while being
listed fails alone), plans the USB bandwidth, keeps every camera of the plan streaming into its
ring buffer (:class:`~cameras.live.streams.CameraStream`) and supervises the streams from one
manager thread: it starts a camera once it is listed completely and settled, restarts a stream
that went silent, replaces a reader stuck inside the SDK, retries a busy camera without ever
resetting it, and asks the API process for a ``hardware_reset`` only after a power-state failure
came back on its one retry. :func:`serve` answers the API process's requests, each in its own
thread, so a preview never waits for a capture; the process's log records go to the API process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from calibration.rgbd import RGBDFrame
from cameras.errors import CameraDeviceError, CameraError, CameraUnavailableError, FrameTimeoutError
from cameras.interface import StreamProfile
from cameras.live.faults import DeviceTracker, Problem, ProblemKind, map_sdk_error
from cameras.live.plan import NETWORK, BandwidthPlan, CaptureGroup, plan_bandwidth, usb_controller_of
from cameras.live.streams import CameraStream, Collector, StartGate, StreamState, StreamStatus
from cameras.live.timing import LiveTiming
from cameras.playback import device_info
from cameras.recording import DeviceInfo, Recording

log = logging.getLogger(__name__)

READY = "ready"  # the first message of a camera process that loaded the SDK
LOG = "log"  # a log record of the camera process, for the API process's logging
START_NOTICE = "starting"  # the serial whose pipeline starts now ("" once it returned): a crash there is its
MAX_REPLACED_READERS = 3  # more readers stuck in the SDK than this: the camera process must be restarted
POWER_STATE_RETRIES = 1  # a power-state failure is retried once before a hardware reset is asked for
WAIT_STEP_S = 0.05  # a capture checks its collectors this often
REPLUG_KINDS = (ProblemKind.USB2, ProblemKind.UNSUPPORTED, ProblemKind.NO_COLOR)  # retried only after a replug

Emit = Callable[..., None]


@dataclass(frozen=True, slots=True)
class StreamRequest:
    """What to stream: the booth's cameras (booth order), the profile, frames after a start that
    never count, hardware sync, the fallback's largest group, one USB controller's budget (MB/s),
    every timeout, and the cameras left out (their start crashed the camera process)."""

    serials: tuple[str, ...]
    profile: StreamProfile
    warmup_frames: int
    hardware_sync: bool
    group_size: int | None
    usb_controller_mb_s: float
    timing: LiveTiming
    excluded: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class ListedDevice:
    """One enumerated device: its info, whether depth and colour sensors are both there, its USB
    controller ("" unknown, ``network`` for DDS), its connection type, the error it raised
    while being listed (then it is not used until it lists cleanly) and the firmware the SDK
    recommends for it."""

    info: DeviceInfo
    complete: bool
    controller: str = ""
    connection: str = ""
    error: str = ""
    recommended_firmware: str = ""  # what this SDK recommends for the device ("" when it does not say)


@dataclass(frozen=True, slots=True)
class Enumeration:
    """One listing of the devices: by serial, the errors of devices whose serial could not even be
    read, and the error of the listing as a whole (then nothing is known)."""

    devices: dict[str, ListedDevice]
    unidentified: tuple[str, ...] = ()
    error: str = ""


@dataclass(frozen=True, slots=True)
class CameraStatus:
    """One camera as the camera process sees it: ``mode`` is ``"streaming"`` (continuously),
    ``"grouped"`` (started per capture: the bandwidth plan's fallback) or ``"idle"`` (not planned);
    ``why_not`` why it may not be used now; ``reset_wanted`` after a power-state failure came back
    on its retry; ``wedged`` when readers stuck in the SDK piled up."""

    serial: str
    mode: str
    listed: bool
    usable: bool
    why_not: str
    stream: StreamStatus | None
    reset_wanted: bool = False
    wedged: bool = False


@dataclass(frozen=True, slots=True)
class ServerStatus:
    """Everything the API process shows of the cameras."""

    is_open: bool
    cameras: dict[str, CameraStatus]
    enumeration: Enumeration
    plan: BandwidthPlan | None


@dataclass(frozen=True, slots=True)
class BurstStats:
    """What the camera process measured during a burst: frame-number gaps in it, the temperature
    (deg C; None when the device does not report it or reading it failed) and the wall-clock time
    (s since the epoch) of its last frame."""

    dropped_frames: int
    temperature_c: float | None
    last_frame_time_s: float


@dataclass(slots=True)
class _Retry:
    """When a camera that is not streaming may be started again."""

    attempts: int = 0  # starts given since it last streamed
    next_s: float = 0.0
    appearance: int = 0  # the tracker's appearance count at the last start (replug detection)
    reset_wanted: bool = False
    given_at_s: float | None = None


@dataclass(slots=True)
class _Collecting:
    serial: str
    collector: Collector
    deadline_s: float


@dataclass(slots=True)
class _State:
    request: StreamRequest | None = None
    plan: BandwidthPlan | None = None
    streams: dict[str, CameraStream] = field(default_factory=dict)
    retries: dict[str, _Retry] = field(default_factory=dict)
    controllers: dict[str, str] = field(default_factory=dict)  # serial -> controller, as last listed


class CameraServer:
    """The SDK side, run inside the camera process; ``rs`` is pyrealsense2 or a fake of it and
    ``context_json`` the context's settings (e.g. DDS discovery), None for the SDK's default."""

    def __init__(self, rs: Any, context_json: str | None = None, wall_clock: Callable[[], float] = time.time,
                 announce: Callable[[str], None] | None = None) -> None:
        self.rs = rs
        self._starts = StartGate(announce)
        self.context = rs.context(context_json) if context_json else rs.context()
        self._wall_clock = wall_clock
        self._lock = threading.RLock()
        self._capture_lock = threading.Lock()
        self._state = _State()
        self._tracker = DeviceTracker(0.0)
        self._enumeration = Enumeration({})
        self._objects: dict[str, Any] = {}
        self._stop = threading.Event()
        self._manager: threading.Thread | None = None
        self._temperature_sensors: dict[str, Any] = {}  # the sensor each camera's temperature was last read from

    def handle(self, op: str, args: tuple[Any, ...], emit: Emit) -> Any:
        handlers: dict[str, Callable[..., Any]] = {
            "ping": self.ping, "enumerate": self.enumerate, "open": self.open, "close": self.close,
            "status": self.status, "capture": self.capture, "latest": self.latest, "reset": self.reset,
            "admit": self.admit,
        }
        if op not in handlers:
            raise CameraError(f"camera process: unknown request {op!r}")
        return handlers[op](*args, emit=emit)

    def ping(self, emit: Emit | None = None) -> bool:
        return True

    # -- enumeration -----------------------------------------------------------------------------

    def list_devices(self) -> tuple[Enumeration, dict[str, Any]]:
        """List every device, each one guarded: one that raises is reported, never the others' loss."""
        try:
            device_list = self.context.query_devices()
            count = len(device_list)
        except RuntimeError as error:
            return Enumeration({}, error=f"query_devices: {error}"), {}
        listed: dict[str, ListedDevice] = {}
        objects: dict[str, Any] = {}
        unidentified: list[str] = []
        for index in range(count):
            try:
                device = device_list[index]
                serial = str(device.get_info(self.rs.camera_info.serial_number))
            except RuntimeError as error:
                unidentified.append(str(error))
                continue
            try:
                listed[serial] = ListedDevice(
                    device_info(self.rs, device), _complete(device),
                    usb_controller_of(_info(self.rs, device, "physical_port"),
                                      _info(self.rs, device, "connection_type") or "USB"),
                    _info(self.rs, device, "connection_type"),
                    recommended_firmware=_info(self.rs, device, "recommended_firmware_version"),
                )
            except RuntimeError as error:
                listed[serial] = ListedDevice(DeviceInfo(serial), complete=False, error=str(error))
                continue
            objects[serial] = device
        return Enumeration(listed, tuple(unidentified)), objects

    def enumerate(self, emit: Emit | None = None) -> Enumeration:
        """The devices as listed now (the manager's listing while streaming)."""
        with self._lock:
            if self._manager is not None:
                return self._enumeration
        enumeration, objects = self.list_devices()
        self._remember(enumeration, objects)
        return enumeration

    def _remember(self, enumeration: Enumeration, objects: dict[str, Any]) -> None:
        with self._lock:
            before = self._enumeration
            if (enumeration.unidentified, enumeration.error) != (before.unidentified, before.error):
                for message in (enumeration.error, *enumeration.unidentified):
                    if message:
                        log.warning("listing the devices: a device failed (serial unknown): %s", message)
            self._enumeration = enumeration
            if enumeration.error:
                return  # a failed listing says nothing about the devices: keep what was known
            self._objects = objects
            for serial, device in enumeration.devices.items():
                if device.controller or serial not in self._state.controllers:
                    self._state.controllers[serial] = device.controller
        self._tracker.update({s: d.complete and not d.error for s, d in enumeration.devices.items()})

    # -- open, close, status -------------------------------------------------------------------

    def open(self, request: StreamRequest, emit: Emit | None = None) -> ServerStatus:
        """Plan the bandwidth and start streaming every planned camera (asynchronously: starts and
        auto-exposure take seconds; the status says where each camera is)."""
        self.close()
        timing = request.timing
        self._tracker = DeviceTracker(timing.replug_settle_s)
        self._stop = threading.Event()
        enumeration, objects = self.list_devices()
        with self._lock:
            self._state = _State(request=request)
        self._remember(enumeration, objects)
        with self._lock:
            self._replan()
            self._manager = threading.Thread(target=self._manage, args=(self._stop,), name="camera-manager",
                                             daemon=True)
            self._manager.start()
        self._supervise_all()
        return self.status()

    def close(self, emit: Emit | None = None) -> None:
        """Stop every stream and the manager; idempotent."""
        with self._lock:
            manager, self._manager = self._manager, None
            streams = list(self._state.streams.values())
            timing = self._state.request.timing if self._state.request else LiveTiming()
            self._state = _State()
        self._stop.set()
        if manager is not None:
            manager.join(timing.poll_s + timing.enumerate_timeout_s)
        readers = [thread for thread in (stream.stop() for stream in streams) if thread is not None]
        deadline = time.monotonic() + timing.frame_timeout_s + timing.stop_timeout_s
        for thread in readers:
            thread.join(max(0.0, deadline - time.monotonic()))
        stuck = [thread.name for thread in readers if thread.is_alive()]
        if stuck:
            log.warning("closing: %d camera readers did not stop (%s); left behind", len(stuck), ", ".join(stuck))

    def status(self, emit: Emit | None = None) -> ServerStatus:
        self.enumerate()  # fresh when nothing streams; the manager's listing otherwise
        with self._lock:
            state = self._state
            enumeration = self._enumeration
            serials = list(state.request.serials) if state.request else []
        serials += sorted(set(enumeration.devices) - set(serials))
        cameras = {serial: self._camera_status(serial) for serial in serials}
        return ServerStatus(state.request is not None, cameras, enumeration, state.plan)

    def _camera_status(self, serial: str) -> CameraStatus:
        with self._lock:
            plan = self._state.plan
            stream = self._state.streams.get(serial)
            retry = self._state.retries.get(serial, _Retry())
        with self._lock:
            excluded = self._state.request is not None and serial in self._state.request.excluded
        mode = "excluded" if excluded else "idle"
        if plan is not None and serial in plan.streaming:
            mode = "streaming"
        elif plan is not None and plan.group_of(serial) is not None:
            mode = "grouped"
        status = stream.status() if stream is not None else None
        wedged = status is not None and status.replaced_readers > MAX_REPLACED_READERS
        return CameraStatus(serial, mode, self._tracker.listed(serial), self._tracker.usable(serial),
                            self._tracker.why_not(serial), status, retry.reset_wanted, wedged)

    # -- planning --------------------------------------------------------------------------------

    def _replan(self) -> None:
        """(Re)plan the booth's cameras whose controller is known; called with the lock held.
        Cameras that change mode are started or stopped; the others keep streaming."""
        state = self._state
        request = state.request
        if request is None:
            return
        known = [(serial, state.controllers[serial]) for serial in request.serials
                 if serial in state.controllers and serial not in request.excluded]
        plan = plan_bandwidth(known, request.profile, request.usb_controller_mb_s, request.hardware_sync,
                              request.group_size)
        if state.plan is not None and plan == state.plan:
            return
        previous = set(state.plan.streaming) if state.plan is not None else set()
        state.plan = plan
        log.info("bandwidth plan: %s", plan.describe())
        for serial in previous - set(plan.streaming):
            stream = state.streams.get(serial)
            if stream is not None:
                stream.stop()
        for serial in plan.streaming:
            if serial in state.streams:
                state.streams[serial].role = plan.role_of(serial)  # takes effect at its next start
        for serial in request.serials:
            if serial not in state.streams and (serial in plan.streaming or plan.group_of(serial)):
                state.streams[serial] = CameraStream(serial, self.rs, self.context, request.profile,
                                                     request.warmup_frames, request.timing.frame_timeout_s,
                                                     plan.role_of(serial), self._wall_clock, self._starts)
                state.retries[serial] = _Retry()

    # -- the manager thread ----------------------------------------------------------------------

    def _manage(self, stop: threading.Event) -> None:
        with self._lock:
            request = self._state.request
        if request is None:
            return
        next_temperature = time.monotonic()
        while not stop.wait(request.timing.poll_s):
            try:
                enumeration, objects = self.list_devices()
                self._remember(enumeration, objects)
                with self._lock:
                    self._replan()
                self._supervise_all()
                every = time.monotonic() >= next_temperature
                self._read_temperatures(every)
                if every:
                    next_temperature = time.monotonic() + request.timing.temperature_s
            except Exception:  # the manager must outlive any one bad tick
                log.exception("camera manager: a supervision round failed")

    def _supervise_all(self) -> None:
        with self._lock:
            plan = self._state.plan
            streaming = list(plan.streaming) if plan is not None else []
        for serial in streaming:
            self._supervise(serial)

    def _supervise(self, serial: str) -> None:
        with self._lock:
            stream = self._state.streams.get(serial)
            retry = self._state.retries.get(serial)
            request = self._state.request
            listed_device = self._enumeration.devices.get(serial)
            device = self._objects.get(serial)
        if stream is None or retry is None or request is None:
            return
        timing = request.timing
        status = stream.status()
        listed = self._tracker.listed(serial)
        networked = listed_device is not None and listed_device.controller == NETWORK
        came_back = self._tracker.appearances(serial) != retry.appearance
        if status.sdk_call and self._stuck(stream, status, timing, listed, networked and not came_back):
            return
        if status.state in (StreamState.SETTLING, StreamState.STREAMING):
            self._supervise_streaming(stream, status, retry, timing, listed, networked)
            return
        if status.state == StreamState.STARTING:
            return
        if listed_device is not None and listed_device.error:
            stream.fail(Problem(ProblemKind.ENUMERATING, f"listing it failed: {listed_device.error}",
                                "wait: it is used again once it lists cleanly; replug it if this persists"))
            return
        if not self._tracker.usable(serial) or device is None:
            self._not_usable(stream, timing)
            return
        now = time.monotonic()
        problem = status.problem
        if retry.given_at_s is not None and status.state == StreamState.FAILED and problem is not None:
            self._schedule_retry(serial, retry, problem, timing, retry.given_at_s)
            retry.given_at_s = None
        if now < retry.next_s:
            return
        needs_replug = problem is not None and problem.kind in REPLUG_KINDS
        if needs_replug and retry.appearance == self._tracker.appearances(serial):
            return  # only a replug can change this
        if retry.reset_wanted:
            return  # the API process decides on the reset
        retry.attempts += 1
        retry.appearance = self._tracker.appearances(serial)
        retry.given_at_s = now
        stream.give(device, listed_device.info.usb_type if listed_device is not None else "")

    def _schedule_retry(self, serial: str, retry: _Retry, problem: Problem, timing: LiveTiming, at_s: float) -> None:
        if problem.kind == ProblemKind.BUSY:
            retry.next_s = at_s + timing.busy_retry_s
        elif problem.kind == ProblemKind.POWER_STATE:
            if retry.attempts > POWER_STATE_RETRIES:
                retry.reset_wanted = True
                log.warning("camera %s: power-state failure again after %d retry: asking for a hardware reset",
                            serial, POWER_STATE_RETRIES)
            retry.next_s = at_s + timing.poll_s
        else:
            retry.next_s = at_s + min(timing.retry_max_s, 2.0 ** retry.attempts)

    def _supervise_streaming(
        self, stream: CameraStream, status: StreamStatus, retry: _Retry, timing: LiveTiming, listed: bool,
        networked: bool,
    ) -> None:
        """A streaming camera that went silent: gone from the list, its host silent (DDS), or stalled.

        A silent DDS camera is not restarted while it is still listed: librealsense can keep a
        SIGKILLed host's devices listed for a minute, and starting a pipeline on one blocks the
        whole camera process (``start`` holds the GIL) until its control request times out. Its
        pipeline resumes when the host is back; a host that came back as a new device is started anew.
        """
        now = time.monotonic()
        if status.state == StreamState.STREAMING and status.silent_s <= timing.frame_timeout_s:
            retry.attempts, retry.next_s, retry.reset_wanted, retry.given_at_s = 0, 0.0, False, None
        elif not listed and status.silent_s > timing.frame_timeout_s:
            stream.fail(Problem(ProblemKind.DISCONNECTED, "disconnected while streaming",
                                "check its cable; it streams again once it is back"))
            stream.restart("it left the device list")
        elif networked and status.silent_s > timing.frame_timeout_s:
            stream.fail(Problem(ProblemKind.DISCONNECTED, f"its camera-host has sent no frame for "
                                f"{status.silent_s:.0f} s (stopped, or the network is down)",
                                "check its camera-host PC and the network; it streams again once it sends"))
        elif status.silent_s > timing.stall_s:
            stream.fail(Problem(ProblemKind.STALLED, f"no frame for {status.silent_s:.1f} s",
                                "its stream is restarted; replug it if this persists"))
            stream.restart(f"no frame for {status.silent_s:.1f} s")
            retry.next_s = now + min(timing.retry_max_s, 2.0 ** retry.attempts)

    def _stuck(self, stream: CameraStream, status: StreamStatus, timing: LiveTiming, listed: bool,
               host_silent: bool) -> bool:
        """Handle a reader inside one SDK call for too long; True when it is (then nothing else is done).
        ``host_silent``: a DDS camera whose host has not come back as a new device since its start:
        its reader is left waiting (a new one would start a pipeline on a dead host, see above)."""
        limits = {"try_wait_for_frames": timing.stuck_s, "start": timing.start_timeout_s + timing.ipc_margin_s,
                  "configure": timing.start_timeout_s, "stop": timing.stop_timeout_s + timing.ipc_margin_s}
        if status.in_sdk_s <= limits.get(status.sdk_call, timing.start_timeout_s):
            return False
        if status.sdk_call == "try_wait_for_frames":
            if not listed or not self._tracker.usable(stream.serial) or host_silent:
                stream.fail(Problem(ProblemKind.DISCONNECTED, "disconnected while streaming (its wait is blocked)",
                                    "check its cable or its camera-host; it streams again once it is back"))
                return True
            stream.replace_reader(f"back after being lost; its wait blocked for {status.in_sdk_s:.1f} s")
            return True
        stream.fail(Problem(ProblemKind.WEDGED, f"librealsense did not return from {status.sdk_call}() "
                            f"within {status.in_sdk_s:.0f} s",
                            "a new reader takes over; the camera process is restarted if this repeats"))
        stream.replace_reader(f"{status.sdk_call}() hung")
        return True

    def _not_usable(self, stream: CameraStream, timing: LiveTiming) -> None:
        serial = stream.serial
        if self._tracker.incomplete_for_s(serial) > timing.incomplete_grace_s:
            stream.fail(Problem(ProblemKind.NO_COLOR, "listed without its colour sensor (a depth-only device)",
                                "check the camera (or its camera-host): a capture needs depth and colour"))
        elif not self._tracker.listed(serial):
            stream.fail(Problem(ProblemKind.DISCONNECTED, "not connected",
                                "check its cable (or its camera-host); it is used once it is listed"))

    def _read_temperatures(self, every: bool) -> None:
        """Read the temperature of every streaming camera, or (``every`` False) of those just started."""
        with self._lock:
            streams = list(self._state.streams.values())
        for stream in streams:
            sensor = stream.depth_sensor()
            if sensor is not None and (every or self._temperature_sensors.get(stream.serial) is not sensor):
                self._temperature_sensors[stream.serial] = sensor
                stream.temperature_c = self._temperature(stream.serial, sensor)

    def _temperature(self, serial: str, sensor: Any) -> float | None:
        for name in ("asic_temperature", "projector_temperature"):
            option = getattr(self.rs.option, name, None)
            try:
                if option is not None and sensor.supports(option):
                    return float(sensor.get_option(option))
            except RuntimeError as error:  # a temperature is never worth a camera's frames
                log.info("camera %s: reading %s failed: %s", serial, name, error)
        return None

    def admit(self, serial: str, emit: Emit | None = None) -> None:
        """Take a camera left out of the plan back in (it is planned and started at the next poll)."""
        with self._lock:
            request = self._state.request
            if request is None or serial not in request.excluded:
                return
            self._state.request = dataclasses.replace(
                request, excluded=tuple(s for s in request.excluded if s != serial))
            self._replan()
        log.info("camera %s: taken back into the bandwidth plan", serial)

    # -- reset -----------------------------------------------------------------------------------

    def reset(self, serial: str, emit: Emit | None = None) -> None:
        """Issue a ``hardware_reset`` (the API process's reset policy allowed it)."""
        with self._lock:
            device = self._objects.get(serial)
            stream = self._state.streams.get(serial)
            retry = self._state.retries.get(serial)
        if device is None:
            raise CameraUnavailableError(serial, "not connected: cannot reset")
        if stream is not None:
            stream.stop()
        try:
            device.hardware_reset()
        except RuntimeError as error:
            raise map_sdk_error(serial, error, "hardware_reset") from error
        finally:
            self._tracker.forget(serial)
            if retry is not None:
                retry.attempts, retry.reset_wanted, retry.next_s, retry.given_at_s = 0, False, 0.0, None
        log.warning("camera %s: hardware reset issued; it is used again once it has re-enumerated", serial)

    # -- captures and previews -------------------------------------------------------------------

    def latest(self, serial: str, emit: Emit | None = None) -> RGBDFrame | None:
        with self._lock:
            stream = self._state.streams.get(serial)
        return stream.latest() if stream is not None else None

    def capture(self, serials: Sequence[str], frames: int, emit: Emit) -> None:
        """The next ``frames`` settled framesets of every camera in ``serials`` that arrive after
        this call, all streaming cameras at once; then the plan's groups one after the other.
        Emits ``("result", serial, Recording | CameraDeviceError, BurstStats | None)`` per camera."""
        with self._capture_lock:
            with self._lock:
                request, plan = self._state.request, self._state.plan
            if request is None or plan is None:
                raise CameraError("camera process: capture before open")
            streaming = [serial for serial in serials if serial in plan.streaming]
            self._collect(streaming, frames, request, emit, starting=False)
            for group in plan.groups:
                members = [serial for serial in group.serials if serial in serials]
                if members:
                    self._capture_group(group, members, frames, request, emit)
            for serial in serials:
                if serial not in plan.streaming and plan.group_of(serial) is None:
                    emit("result", serial, self._unplanned(serial), None)

    def _unplanned(self, serial: str) -> CameraDeviceError:
        why = self._tracker.why_not(serial) or "not listed when the bandwidth was planned"
        return CameraUnavailableError(serial, why)

    def _collect(self, serials: Sequence[str], frames: int, request: StreamRequest, emit: Emit,
                 starting: bool) -> None:
        timing = request.timing
        fps = request.profile.fps
        now = time.monotonic()
        waiting: list[_Collecting] = []
        for serial in serials:
            with self._lock:
                stream = self._state.streams.get(serial)
            refusal = self._refusal(serial, stream, starting)
            if refusal is not None or stream is None:
                emit("result", serial, refusal or self._unplanned(serial), None)
                continue
            status = stream.status()
            remaining_settle = max(0, request.warmup_frames - status.settle_frames)
            budget = timing.frame_timeout_s + frames / fps
            if status.state != StreamState.STREAMING:
                budget += remaining_settle / fps
            if status.state in (StreamState.IDLE, StreamState.STARTING, StreamState.FAILED) or starting:
                budget += timing.start_timeout_s
            waiting.append(_Collecting(serial, stream.add_collector(frames), now + budget))
        while waiting:
            now = time.monotonic()
            for item in list(waiting):
                if item.collector.done.is_set() or now >= item.deadline_s:
                    waiting.remove(item)
                    emit("result", item.serial, *self._outcome(item, frames, timing.frame_timeout_s))
            if waiting:
                waiting[0].collector.done.wait(WAIT_STEP_S)

    def _refusal(self, serial: str, stream: CameraStream | None, starting: bool) -> CameraDeviceError | None:
        """Why a camera cannot take part in a capture now, or None."""
        if stream is None:
            return None
        status = stream.status()
        if status.state in (StreamState.SETTLING, StreamState.STREAMING, StreamState.STARTING):
            problem = status.problem
            if problem is not None and problem.kind in (ProblemKind.NO_COLOR, ProblemKind.DISCONNECTED):
                return problem.error(serial)
            return None
        if not self._tracker.usable(serial):
            if status.problem is not None and status.problem.kind == ProblemKind.NO_COLOR:
                return status.problem.error(serial)
            return CameraUnavailableError(serial, self._tracker.why_not(serial))
        if starting:
            return None
        if status.problem is not None:
            return status.problem.error(serial)
        return None  # usable and idle: the manager starts it within a poll

    def _outcome(self, item: _Collecting, frames: int,
                 frame_timeout_s: float) -> tuple[Recording | CameraDeviceError, BurstStats | None]:
        with self._lock:
            stream = self._state.streams.get(item.serial)
        if stream is None:
            return self._unplanned(item.serial), None
        stream.remove_collector(item.collector)
        collected = item.collector.framesets
        recording = stream.recording(item.collector) if len(collected) >= frames else None
        if recording is not None:
            numbers = [frameset.depth_number for frameset in collected]
            gaps = sum(max(0, b - a - 1) for a, b in itertools.pairwise(numbers))
            return recording, BurstStats(gaps, stream.temperature_c, collected[-1].arrived_s)
        return self._shortfall(stream, len(collected), frames, frame_timeout_s), None

    def _shortfall(self, stream: CameraStream, got: int, frames: int, frame_timeout_s: float) -> CameraDeviceError:
        serial = stream.serial
        status = stream.status()
        counted = f"{got} of {frames} frames"
        if status.problem is None and status.silent_s > frame_timeout_s and self._tracker.listed(serial):
            # the camera fell silent: its health says so from now on (until a settled frameset),
            # not "settling", and the monitor restarts it once it stays silent for stall_s
            stream.fail(Problem(ProblemKind.STALLED, f"no frame for {status.silent_s:.1f} s during a capture",
                                "its stream is restarted; replug it if this persists"))
            status = stream.status()
        if not self._tracker.listed(serial):
            return CameraUnavailableError(serial, f"unplugged or disconnected during the capture ({counted})")
        if status.problem is not None:
            problem = status.problem
            return type(problem.error(serial))(serial, f"{problem.detail} ({counted}; {problem.action})")
        if status.state in (StreamState.STARTING, StreamState.SETTLING, StreamState.IDLE):
            return FrameTimeoutError(serial, f"still starting or settling its auto-exposure "
                                             f"({status.settle_frames} frames since its start; {counted})")
        return FrameTimeoutError(serial, f"no frame in time ({counted})")

    def _capture_group(self, group: CaptureGroup, members: Sequence[str], frames: int, request: StreamRequest,
                       emit: Emit) -> None:
        """The fallback: start the group's cameras, take their next settled framesets, stop them."""
        started: list[CameraStream] = []
        ready: list[str] = []
        for serial in members:
            with self._lock:
                stream = self._state.streams.get(serial)
                device = self._objects.get(serial)
                listed = self._enumeration.devices.get(serial)
            if stream is None or device is None or not self._tracker.usable(serial):
                emit("result", serial, CameraUnavailableError(serial, self._tracker.why_not(serial) or
                                                              "not connected"), None)
                continue
            stream.role = group.roles[group.serials.index(serial)]
            stream.give(device, listed.info.usb_type if listed is not None else "")
            started.append(stream)
            ready.append(serial)
        try:
            self._collect(ready, frames, request, emit, starting=True)
        finally:
            readers = [(stream, stream.stop()) for stream in started]
            deadline = time.monotonic() + request.timing.frame_timeout_s + request.timing.stop_timeout_s
            for stream, reader in readers:
                if reader is not None:
                    reader.join(max(0.0, deadline - time.monotonic()))
                    if reader.is_alive():
                        log.warning("camera %s: its pipeline did not stop within %.0f s (librealsense deadlock)",
                                    stream.serial, request.timing.stop_timeout_s)


def _complete(device: Any) -> bool:
    sensors = list(device.query_sensors())
    return any(s.is_depth_sensor() for s in sensors) and any(s.is_color_sensor() for s in sensors)


def _info(rs: Any, device: Any, key: str) -> str:
    field_ = getattr(rs.camera_info, key, None)
    if field_ is None or not device.supports(field_):
        return ""
    return str(device.get_info(field_))


# --------------------------------------------------------------------------------------------
# The process's loop


class _PipeLogHandler(logging.Handler):
    """Sends the camera process's log records to the API process, which logs them as its own."""

    def __init__(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        super().__init__(logging.INFO)
        self._send = send

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(OSError, ValueError):  # the API process went away
            self._send((0, LOG, record.levelno, record.name, record.getMessage(), record_serial(record)))


def record_serial(record: logging.LogRecord) -> str | None:
    """The camera a camera-layer record is about: its ``serial`` extra, else the serial its
    "camera %s: ..." message names (every camera-layer message about a camera starts so)."""
    serial = getattr(record, "serial", None)
    if serial is None and isinstance(record.msg, str) and record.msg.startswith("camera %s"):
        args = record.args if isinstance(record.args, tuple) else ()
        serial = args[0] if args and isinstance(args[0], str) else None
    return serial


def serve(connection: Connection, rs_loader: Callable[[], Any], context_json: str | None = None) -> None:
    """The camera process's loop: ``(id, op, args)`` requests in, each answered in its own thread;
    ``(id, "event", kind, serial, payload, stats)`` progress and one ``(id, "done", value)`` or
    ``(id, "failed", error)`` out, plus ``(0, "log", level, logger, message, serial)`` records."""
    send_lock = threading.Lock()

    def send(message: tuple[Any, ...]) -> None:
        with send_lock:
            connection.send(message)

    root = logging.getLogger("cameras")
    root.addHandler(_PipeLogHandler(send))
    root.setLevel(logging.INFO)
    root.propagate = False  # the API process logs them; a handler the spawn re-import configured must not
    def announce(serial: str) -> None:
        with contextlib.suppress(OSError, ValueError):
            send((0, START_NOTICE, serial))

    try:
        server = CameraServer(rs_loader(), context_json, announce=announce)
    except Exception as error:  # e.g. pyrealsense2 missing: tell the supervisor instead of dying mute
        send((0, "failed", CameraError(f"camera process cannot load the SDK: {error!r}")))
        return
    send((0, READY, None))

    def answer(request_id: int, op: str, args: tuple[Any, ...]) -> None:
        def emit(*event: Any) -> None:
            send((request_id, "event", *event))

        try:
            value = server.handle(op, args, emit)
        except CameraError as error:
            reply: tuple[Any, ...] = (request_id, "failed", error)
        except Exception as error:  # a bug or an unexpected SDK error must not end the loop
            log.exception("camera process: %s failed", op)
            reply = (request_id, "failed", CameraError(f"{op}: {type(error).__name__}: {error}"))
        else:
            reply = (request_id, "done", value)
        with contextlib.suppress(OSError, ValueError):
            send(reply)

    while True:
        try:
            request_id, op, args = connection.recv()
        except (EOFError, OSError):
            server.close()
            return  # the API process went away
        if op == "exit":
            server.close()
            send((request_id, "done", None))
            return
        threading.Thread(target=answer, args=(request_id, op, args), name=f"request-{op}", daemon=True).start()

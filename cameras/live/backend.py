"""The live backend: the booth's RealSense cameras (USB, or DDS through librealsense itself),
streaming all the time inside the supervised camera process.

:class:`LiveBackend` is the API process's face of it (the :class:`~cameras.interface.CameraBackend`
Protocol). ``open`` starts every camera of the bandwidth plan streaming; ``capture`` takes the
next N framesets of every camera that arrive after it was asked, all cameras at once, then checks
that the cube stayed still (:mod:`cameras.live.stillness`): a cube that moved fails the capture,
naming the cameras that saw it move; ``latest_frame`` is the newest frame of a camera's ring
buffer, for previews (no camera starts or stops for a preview). A monitor thread asks the camera
process for its status every ``LiveTiming.monitor_s``: it restarts a dead camera process (and its
streams), issues the hardware resets the camera process asks for when the :class:`ResetPolicy`
allows one, and replaces a camera process whose SDK calls have wedged, between captures.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from calibration.rgbd import RGBDFrame
from calibration.segmentation import SegmentationParams
from cameras.booth_config import BoothConfig
from cameras.errors import CameraDeviceError, CameraError, CameraProcessError, CameraUnavailableError
from cameras.hosts import HostDirectory, host_losses, quiet_after_s
from cameras.interface import (
    Burst,
    CameraHealth,
    CameraResult,
    CameraState,
    CaptureSettings,
    StreamProfile,
    capture_settings,
)
from cameras.live.faults import ProblemKind, ResetPolicy
from cameras.live.plan import BandwidthPlan, DeviceMap, map_devices
from cameras.live.server import BurstStats, CameraStatus, ServerStatus, StreamRequest
from cameras.live.stillness import check_recordings, motion_failures
from cameras.live.streams import StreamState, StreamStatus
from cameras.live.supervisor import CameraProcessDownError, Supervisor
from cameras.live.timing import LiveTiming
from cameras.recording import DeviceInfo, Recording

log = logging.getLogger(__name__)

WEDGED_RESTART_GAP_S = 600.0  # a camera process whose SDK calls wedged is replaced at most this often
QUARANTINE_S = 300.0  # a camera whose start crashed the camera process is left out this long (doubling)
DISCONNECTED_KINDS = (ProblemKind.DISCONNECTED, ProblemKind.ENUMERATING)


def load_pyrealsense2() -> Any:
    """The real SDK (the default ``rs_loader``); imported only inside the camera process."""
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK is loaded in the camera process only

    return rs


class LiveBackend:
    """The booth's cameras, live. ``booth`` names them by row; ``settings`` default to booth.toml
    ``[capture]``; ``rs_loader`` returns the SDK module inside the camera process (a fake in tests);
    ``dds_domain`` also finds cameras served over DDS on that domain (``booth camera-host``);
    ``segmentation`` finds the cube for the stillness check (booth.toml's ``[segmentation]``);
    ``clock`` is monotonic seconds for the daily reset cap."""

    name = "live"

    def __init__(
        self,
        booth: BoothConfig,
        settings: CaptureSettings | None = None,
        rs_loader: Callable[[], Any] = load_pyrealsense2,
        timing: LiveTiming | None = None,
        clock: Callable[[], float] = time.monotonic,
        dds_domain: int | None = None,
        segmentation: SegmentationParams | None = None,
    ) -> None:
        self._booth = booth
        self._settings = settings or capture_settings(booth)
        self._timing = timing or LiveTiming(frame_timeout_s=self._settings.frame_timeout_s)
        self.supervisor = Supervisor(rs_loader, self._timing, context_json=_context_json(dds_domain))
        self._resets = ResetPolicy(self._settings.max_resets_per_day, clock)
        self._segmentation = segmentation or SegmentationParams()
        self._profile = self._settings.profile
        self._open = False
        self._opened_in = 0  # the camera process start whose streams were opened
        self._open_lock = threading.Lock()
        self._capturing: set[str] = set()
        self._status: ServerStatus | None = None
        self._last_wedged_restart_s = -WEDGED_RESTART_GAP_S
        self._monitor: threading.Thread | None = None
        self._stop_monitor = threading.Event()
        self._notes: dict[str, str] = {}  # serial -> what the monitor did about it (a reset, a refused reset)
        self._quarantine: dict[str, tuple[float, int]] = {}  # serial -> (left out until, crashes so far)
        self._clock = clock
        self.last_capture_s: dict[str, float] = {}  # the last capture's seconds: "frames", "stillness"
        self.hosts = HostDirectory(booth, dds_domain)  # which PC serves each camera (DDS camera hosts)

    @property
    def booth(self) -> BoothConfig:
        return self._booth

    @property
    def profile(self) -> StreamProfile:
        """The stream profile the cameras are (to be) opened with."""
        return self._profile

    @property
    def resets(self) -> ResetPolicy:
        return self._resets

    # -- the camera process ----------------------------------------------------------------------

    def _request(self, op: str, *args: Any, timeout_s: float | None = None) -> Any:
        """A request to the camera process, whose streams are (re)opened first when it is new."""
        self._reopen_if_needed()
        return self.supervisor.request(op, *args, timeout_s=timeout_s or self._timing.message_timeout_s)

    def _reopen_if_needed(self) -> None:
        """Open the streams in a camera process that has not opened them (a new one after a crash).
        A crash while starting one camera leaves that camera out, and the others are opened again."""
        with self._open_lock:
            for _ in range(len(self._booth.serials) + 1):
                starts = self.supervisor.ensure_started()
                self._quarantine_crashers()
                if not self._open or starts == self._opened_in:
                    return
                try:
                    self._status = self.supervisor.request("open", self._stream_request(),
                                                           timeout_s=self._open_timeout_s)
                except CameraProcessDownError:
                    if not self.supervisor.crashed_starting:
                        raise
                else:
                    self._opened_in = starts
                    return

    @property
    def _open_timeout_s(self) -> float:
        # listing DDS devices the first time waits for discovery (about 3 s)
        return self._timing.message_timeout_s + self._timing.enumerate_timeout_s

    def _stream_request(self) -> StreamRequest:
        settings = self._settings
        return StreamRequest(self._booth.serials, self._profile, settings.warmup_frames, settings.hardware_sync,
                             settings.group_size, settings.usb_controller_mb_s, self._timing,
                             excluded=tuple(self._quarantine))

    def _quarantine_crashers(self) -> None:
        """Leave out the cameras whose pipeline start crashed the camera process (librealsense
        segfaults on some devices): one such camera must not take the whole booth down in a loop."""
        while self.supervisor.crashed_starting:
            serial = self.supervisor.crashed_starting.pop(0)
            _, crashes = self._quarantine.get(serial, (0.0, 0))
            crashes += 1
            hold_s = QUARANTINE_S * 2 ** (crashes - 1)
            self._quarantine[serial] = (self._clock() + hold_s, crashes)
            log.error("camera %s: the camera process crashed while starting it (%d times); it is left out for "
                      "%.0f s", serial, crashes, hold_s)

    def _admit_released(self) -> None:
        now = self._clock()
        for serial, (until_s, crashes) in list(self._quarantine.items()):
            if now >= until_s:
                self._request("admit", serial)
                self._quarantine[serial] = (float("inf"), crashes)  # admitted; a new crash re-quarantines it
                self._notes[serial] = f"the camera process crashed while starting it {crashes} time(s)"

    def _order(self, serials: Sequence[str]) -> list[str]:
        known = [serial for serial in self._booth.serials if serial in serials]
        return known + sorted(set(serials) - set(known))

    # -- listing ---------------------------------------------------------------------------------

    def list_devices(self) -> tuple[DeviceInfo, ...]:
        try:
            enumeration = self._request("enumerate")
        except CameraProcessDownError as error:
            raise CameraError(f"live backend: cannot list cameras: {error}") from error
        devices = enumeration.devices
        return tuple(devices[serial].info for serial in self._order(list(devices)))

    def device_map(self) -> DeviceMap:
        """Connected cameras against booth.toml: positions, missing and unknown serials."""
        return map_devices(self._booth, [device.serial for device in self.list_devices()])

    def streams(self) -> dict[str, StreamStatus]:
        """Each planned camera's stream: state, problem and counters (starts, stops, restarts...)."""
        status = self._fresh_status()
        if status is None:
            return {}
        return {serial: camera.stream for serial, camera in status.cameras.items() if camera.stream is not None}

    def plan(self) -> BandwidthPlan | None:
        """The bandwidth plan of the open backend (None before open)."""
        status = self._fresh_status()
        return status.plan if status is not None else None

    def status(self) -> ServerStatus | None:
        """The camera process's view now: every camera's listing, stream and the plan (None when it is down)."""
        return self._fresh_status()

    # -- open and close --------------------------------------------------------------------------

    def open(self, profile: StreamProfile | None = None) -> None:
        self._profile = profile or self._settings.profile
        self._open = True
        self._opened_in = 0
        self.hosts.start()
        try:
            self._reopen_if_needed()
        except CameraProcessDownError as error:
            self._open = False
            raise CameraError(f"live backend: cannot start the camera process: {error}") from error
        if self._monitor is None:
            self._stop_monitor = threading.Event()
            self._monitor = threading.Thread(target=self._watch, args=(self._stop_monitor,), name="camera-monitor",
                                             daemon=True)
            self._monitor.start()

    def close(self) -> None:
        self._open = False
        self._stop_monitor.set()
        if self._monitor is not None:
            self._monitor.join()
            self._monitor = None
        self.supervisor.close()
        self.hosts.close()
        self._status = None

    # -- the monitor -----------------------------------------------------------------------------

    def _watch(self, stop: threading.Event) -> None:
        while not stop.wait(self._timing.monitor_s):
            try:
                self._monitor_once()
            except CameraError as error:
                log.warning("camera monitor: %s", error)
            except Exception:  # the monitor must outlive any one bad round
                log.exception("camera monitor: a round failed")

    def _monitor_once(self) -> None:
        if not self._open:
            return
        if not self.supervisor.check():
            log.warning("camera monitor: the camera process was restarted; its cameras start streaming again")
        self._admit_released()
        status = self._fresh_status()
        if status is None:
            return
        for camera in status.cameras.values():
            stream = camera.stream
            if stream is not None and stream.state == StreamState.STREAMING and stream.problem is None:
                self._resets.succeeded(camera.serial)
            if camera.reset_wanted:
                self._reset(camera.serial)
        wedged = [camera.serial for camera in status.cameras.values() if camera.wedged]
        now = time.monotonic()
        if wedged and not self._capturing and now - self._last_wedged_restart_s >= WEDGED_RESTART_GAP_S:
            self._last_wedged_restart_s = now
            self.supervisor.restart(f"SDK calls of cameras {', '.join(wedged)} wedged")

    def _reset(self, serial: str) -> None:
        if not self._resets.claim(serial):
            self._notes[serial] = (f"a hardware reset would be next, but its resets are used up "
                                   f"({self._resets.max_per_day} a day, one per failure): replug the camera")
            return
        try:
            self._request("reset", serial, timeout_s=self._timing.enumerate_timeout_s)
        except CameraError as error:
            self._notes[serial] = f"hardware reset failed: {error}"
            log.warning("camera %s: hardware reset failed: %s", serial, error)
        else:
            self._notes[serial] = "hardware reset issued: it is used again once it has re-enumerated"

    def _fresh_status(self) -> ServerStatus | None:
        try:
            self._status = self._request("status")
        except CameraProcessDownError:
            self._status = None
        return self._status

    # -- capture ---------------------------------------------------------------------------------

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        """The next ``frames`` framesets of every camera that arrive after this call (``height`` is
        ignored: the cube is physically there). A cube that moved fails every camera's result."""
        if not self._open:
            raise CameraError("live backend: capture before open() (or after close())")
        if frames < 1:
            raise CameraError(f"live backend: a burst needs at least one frame, not {frames}")
        targets = tuple(serials) if serials is not None else self._booth.serials
        return Burst("live", iter(self._capture(targets, frames)))

    def _capture(self, targets: Sequence[str], frames: int) -> list[CameraResult]:
        known = [serial for serial in targets if serial in self._booth.serials and not self._left_out(serial)]
        outcomes: dict[str, Recording | CameraDeviceError] = {
            serial: CameraUnavailableError(serial, "not in booth.toml") for serial in targets
            if serial not in self._booth.serials
        }
        outcomes |= {serial: CameraProcessError(serial, self._left_out(serial)) for serial in targets
                     if serial in self._booth.serials and self._left_out(serial)}
        self._capturing = set(known)
        started = time.perf_counter()
        streaming_before = self._streaming(known)
        try:
            outcomes |= self._collect(known, frames)
        finally:
            self._capturing = set()
        collected = time.perf_counter()
        outcomes |= self._host_losses(outcomes, streaming_before)
        outcomes |= self._stillness(outcomes)
        self.last_capture_s = {"frames": collected - started, "stillness": time.perf_counter() - collected}
        log.info("captured %d of %d cameras: frames %.2f s, stillness check %.2f s",
                 sum(isinstance(o, Recording) for o in outcomes.values()), len(targets),
                 self.last_capture_s["frames"], self.last_capture_s["stillness"])
        return [CameraResult(serial, recording=o) if isinstance(o, Recording) else CameraResult(serial, error=o)
                for serial, o in ((serial, outcomes[serial]) for serial in targets)]

    def _collect(self, serials: Sequence[str], frames: int) -> dict[str, Recording | CameraDeviceError]:
        outcomes: dict[str, Recording | CameraDeviceError] = {}
        if not serials:
            return outcomes
        try:
            self._reopen_if_needed()
            events = self.supervisor.stream("capture", tuple(serials), frames, timeout_s=self._timing.message_timeout_s)
            for event in events:
                if event[0] == "result":
                    _, serial, outcome, stats = event
                    outcomes[serial] = outcome
                    if isinstance(stats, BurstStats) and stats.dropped_frames:
                        log.info("camera %s: %d frames dropped during the capture", serial, stats.dropped_frames)
        except CameraProcessDownError as error:
            for serial in serials:
                outcomes.setdefault(serial, CameraProcessError(serial, f"{error}; the camera process is restarted"))
        except CameraError as error:
            for serial in serials:
                outcomes.setdefault(serial, CameraDeviceError(serial, f"capture failed: {error}"))
        for serial in serials:
            outcomes.setdefault(serial, CameraDeviceError(serial, "the camera process gave no result"))
        return outcomes

    def _streaming(self, serials: Sequence[str]) -> set[str]:
        """The cameras of ``serials`` streaming settled frames now (a host lost later is lost during the capture)."""
        status = self._fresh_status()
        if status is None:
            return set()
        return {serial for serial in serials if (camera := status.cameras.get(serial)) is not None
                and camera.stream is not None and camera.stream.state == StreamState.STREAMING}

    def _host_losses(self, outcomes: dict[str, Recording | CameraDeviceError],
                     streaming_before: set[str]) -> dict[str, CameraDeviceError]:
        """A host lost during the capture fails it whole (:func:`cameras.hosts.host_losses`)."""
        if not any(isinstance(outcome, CameraDeviceError) for outcome in outcomes.values()):
            return {}
        status = self._fresh_status()
        now, quiet_s = time.time(), quiet_after_s(self._profile.fps)
        silent = {serial for serial in outcomes if status is None or (camera := status.cameras.get(serial)) is None
                  or camera.stream is None or camera.stream.last_frame_s is None
                  or now - camera.stream.last_frame_s > quiet_s}
        errors = host_losses(outcomes, self.hosts.hosts(list(outcomes)), streaming_before, silent)
        if errors:
            log.error("capture abandoned whole: %s", next(iter(errors.values())).message)
        return errors

    def _stillness(self, outcomes: dict[str, Recording | CameraDeviceError]) -> dict[str, CameraDeviceError]:
        """Check every recording's cube; when any moved, every camera's result is an error."""
        recordings = {s: r for s, r in outcomes.items() if isinstance(r, Recording)}
        if not self._settings.stillness_check or not recordings:
            return {}
        checks = check_recordings(recordings, self._segmentation)
        for serial, check in checks.items():
            if check.moved:
                log.warning("camera %s: the cube moved during the capture: %s", serial, check.describe())
        return motion_failures(outcomes, checks)

    # -- previews --------------------------------------------------------------------------------

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        """The newest settled frame of ``serial`` from its ring buffer (a camera the bandwidth plan
        captures in groups: its last capture's), None when it has none; never starts a camera."""
        if not self._open:
            raise CameraError("live backend: preview before open() (or after close())")
        if serial not in self._booth.serials:
            return None
        try:
            return self._request("latest", serial)
        except CameraProcessDownError as error:
            raise CameraError(f"camera {serial}: no preview: {error}") from error

    # -- health ----------------------------------------------------------------------------------

    def health(self) -> dict[str, CameraHealth]:
        try:
            status: ServerStatus | None = self._request("status")
            unreachable = ""
        except CameraError as error:
            status, unreachable = None, str(error)
        cameras = status.cameras if status is not None else {}
        serials = self._order(list(set(self._booth.serials) | set(cameras)))
        unidentified = status.enumeration.unidentified if status is not None else ()
        return {serial: self._health_of(serial, cameras.get(serial), status, unreachable, unidentified)
                for serial in serials}

    def _health_of(self, serial: str, camera: CameraStatus | None, status: ServerStatus | None, unreachable: str,
                   unidentified: tuple[str, ...]) -> CameraHealth:
        stream = camera.stream if camera is not None else None
        listed = camera is not None and camera.listed
        state, detail, action = self._state_of(serial, camera, status, unreachable)
        if not listed and unidentified and not unreachable:
            detail += (f"; {len(unidentified)} device(s) failed while being listed ({unidentified[0]}): "
                       "this camera may be one, re-enumerating")
        if serial not in self._booth.serials:
            detail = (detail + "; " if detail else "") + "not in booth.toml"
        host = self.hosts.host_of(serial)
        if host is not None and state in (CameraState.DISCONNECTED, CameraState.FAILED):
            detail = f"{detail} (camera host {host})" if detail else f"served by camera host {host}"
        note = self._notes.get(serial, "")
        if note and state == CameraState.FAILED:
            action = f"{action}; {note}" if action else note
        return CameraHealth(
            serial, state, listed,
            stream.last_frame_s if stream is not None else None,
            stream.dropped_frames if stream is not None else 0,
            stream.temperature_c if stream is not None else None,
            detail, action,
        )

    def _left_out(self, serial: str) -> str:
        """Why ``serial`` is left out of streaming (its start crashed the camera process), or ""."""
        until_s, crashes = self._quarantine.get(serial, (0.0, 0))
        if until_s == float("inf") or self._clock() >= until_s:
            return ""
        return (f"the camera process crashed while starting this camera ({crashes} time(s)); it is left out "
                f"for {until_s - self._clock():.0f} s more so the other cameras keep streaming: replug it")

    def _state_of(self, serial: str, camera: CameraStatus | None, status: ServerStatus | None,
                  unreachable: str) -> tuple[CameraState, str, str]:
        if left_out := self._left_out(serial):
            return CameraState.FAILED, left_out, "replug it; it is tried again when its time is up"
        if unreachable or status is None:
            return CameraState.FAILED, unreachable or "the camera process is not running", "it is restarted"
        if camera is None or not camera.listed:
            why = camera.why_not if camera is not None else "not connected"
            return CameraState.DISCONNECTED, why, "check its cable (or its camera-host)"
        if not self._open or not status.is_open:
            return CameraState.CLOSED, "", ""
        if serial in self._capturing:
            return CameraState.CAPTURING, "", ""
        stream = camera.stream
        problem = stream.problem if stream is not None else None
        if not camera.usable and (problem is None or problem.kind in DISCONNECTED_KINDS):
            return CameraState.DISCONNECTED, camera.why_not, "wait: it is used once it has enumerated completely"
        if problem is not None:
            state = CameraState.DISCONNECTED if problem.kind in DISCONNECTED_KINDS else CameraState.FAILED
            return state, problem.detail, problem.action
        if camera.mode == "grouped":
            return (CameraState.READY, "started per capture: its USB controller cannot carry every camera streaming",
                    "move cameras to another USB controller or lower booth.toml [capture] fps to stream it")
        if stream is None or stream.state != StreamState.STREAMING:
            settling = stream.settle_frames if stream is not None else 0
            return CameraState.STARTING, f"starting; auto-exposure settling ({settling} frames)", ""
        return CameraState.READY, "", ""


def _context_json(dds_domain: int | None) -> str | None:
    if dds_domain is None:
        return None
    from cameras.dds import dds_context_json  # noqa: PLC0415 - only a DDS booth needs it

    return dds_context_json(dds_domain)


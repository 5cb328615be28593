"""``booth doctor``: the RealSense Viewer's and the Depth Quality Tool's checks, for the whole booth at once.

:func:`examine` watches the live booth's streams for a window (5 s by default) through the streaming
manager's own counters (no camera is started or stopped for it) and reports, per camera: its link
(USB 3.x, USB 2.x, or DDS and the PC serving it), firmware against the one the SDK recommends, the
stream profile achieved (resolution, frames per second measured over the window, frames dropped and
framesets incomplete), temperature, depth fill rate and, where a flat surface (a wall, the floor) is
in view, its spatial noise as the Depth Quality Tool's subpixel RMS (:mod:`calibration.depth_quality`).
Per host (each DDS camera host, and each USB controller of this PC): the bandwidth its cameras use
against the plan and what its link carries, and, for DDS hosts, its clock offset: the arrival time of
frames (this PC's clock) minus their timestamps (the host's clock), which includes the transport's
latency of a few milliseconds. Every finding has a verdict (ok, warn, fail) and the fix.

A booth's clocks need not agree for calibration: a capture takes the framesets that *arrive* after
the request (this PC's clock) and checks that the cube stayed still, so a still cube tolerates any
offset between hosts. What an offset breaks is the frames' own timestamps across hosts: software
that pairs frames of several hosts by timestamp (a scan of a moving person) pairs the wrong ones
once the offset nears half a frame period (17 ms at 30 fps); hence the warning at 10 ms.

A simulated booth (playback, virtual) streams nothing: its report says so and checks what its last
frames show.
"""

from __future__ import annotations

import dataclasses
import re
import statistics
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

import numpy as np

from calibration.depth_quality import FlatSurface, fill_rate, flat_surface
from calibration.rgbd import RGBDFrame
from cameras.dds import serving_host_name
from cameras.errors import CameraError
from cameras.interface import CameraBackend, CameraHealth, CameraState, StreamProfile, capture_settings
from cameras.live.faults import on_usb2
from cameras.live.plan import NETWORK, camera_link_mb_s
from cameras.live.streams import StreamState, StreamStatus

WINDOW_S = 5.0  # how long the streams are watched
SAMPLE_S = 0.5  # the streams' counters are read this often during the window
SETTLE_TIMEOUT_S = 30.0  # a doctor that opened the cameras itself waits this long for them to stream
LISTING_QUIET_S = 5.0  # ... or until no camera was newly listed for this long and the listed ones stream
NETWORK_LINK_MB_S = 110.0  # what one gigabit Ethernet link carries of DDS payload (README's DDS figures)
DDS_BYTES_PER_PIXEL = (2, 3)  # a camera host serves depth as z16 and colour as rgb8
FPS_WARN, FPS_FAIL = 0.9, 0.5  # measured frame rate below these shares of the profile's
DROP_WARN = 0.01  # frames dropped (or framesets incomplete) above this share of those expected
TEMPERATURE_WARN_C, TEMPERATURE_FAIL_C = 50.0, 60.0  # above 60 C the D4xx firmware halves, then cuts the laser
FILL_WARN, FILL_FAIL = 0.8, 0.5
SUBPIXEL_WARN_PX = 0.25  # Intel: ~0.08 px typical; the on-chip calibration's health check asks for < 0.25
CLOCK_WARN_MS = 10.0  # well under half a frame period at 30 fps
BANDWIDTH_WARN = 0.8  # a link used above this share of what it carries has no headroom
COMPARABLE_DOMAINS = ("system_time", "global_time")  # timestamps on a host's clock (not the camera's own)
BASELINES_M = {"D405": 0.018, "D415": 0.055, "D455": 0.095, "D456": 0.095, "D457": 0.095}  # else D43x: 50 mm
DEFAULT_BASELINE_M = 0.050
WORKERS = 2
SURFACE_SEED = 0


class Severity(StrEnum):
    """A finding's verdict, in increasing order of trouble."""

    OK = "ok"
    WARN = "warn"
    FAIL = "fail"


SEVERITY_ORDER = {Severity.OK: 0, Severity.WARN: 1, Severity.FAIL: 2}


def worst(severities: Iterable[Severity]) -> Severity:
    """The most severe of ``severities`` (OK when there are none)."""
    return max(severities, key=SEVERITY_ORDER.__getitem__, default=Severity.OK)


@dataclass(frozen=True, slots=True)
class Finding:
    """One check's outcome: what was checked, what was found and what to do about it ("" when fine)."""

    severity: Severity
    check: str
    detail: str
    fix: str = ""


@dataclass(frozen=True, slots=True)
class CameraCheck:
    """One camera as the doctor saw it. Sizes are ``"WxH"`` ("" when no frame came); rates over the
    window; the clock offset (ms) is arrival minus timestamp where the timestamps are a host's clock."""

    serial: str
    row: int | None
    col: int | None
    host: str | None
    link: str
    name: str
    firmware: str
    recommended_firmware: str
    state: str
    requested: str
    depth_size: str = ""
    color_size: str = ""
    fps: float | None = None
    dropped_frames: int = 0
    incomplete_framesets: int = 0
    restarts: int = 0
    temperature_c: float | None = None
    fill_rate: float | None = None
    surface: FlatSurface | None = None
    clock_offset_ms: float | None = None
    timestamp_domain: str = ""
    findings: tuple[Finding, ...] = ()

    @property
    def verdict(self) -> Severity:
        return worst(finding.severity for finding in self.findings)


@dataclass(frozen=True, slots=True)
class HostCheck:
    """One host's link: a DDS camera host (``link == "network"``) or a USB controller of this PC, its
    cameras, the bandwidth they need at the profile (MB/s), use as measured and what the link carries
    (None: unknown), and (DDS) the host's clock offset (ms, median of its cameras')."""

    name: str
    link: str
    cameras: tuple[str, ...]
    planned_mb_s: float
    in_use_mb_s: float
    budget_mb_s: float | None
    clock_offset_ms: float | None = None
    findings: tuple[Finding, ...] = ()

    @property
    def verdict(self) -> Severity:
        return worst(finding.severity for finding in self.findings)


@dataclass(frozen=True, slots=True)
class DoctorReport:
    """The whole booth: when (UTC), how long the streams were watched (s), which backend, who ran the
    checks (``"service"``: the running service's cameras; ``"doctor"``: cameras the doctor opened), per
    camera and per host, and the findings about the booth as a whole."""

    created_at: str
    window_s: float
    backend: str
    source: str
    cameras: tuple[CameraCheck, ...]
    hosts: tuple[HostCheck, ...]
    findings: tuple[Finding, ...] = ()

    @property
    def verdict(self) -> Severity:
        return worst([*(f.severity for f in self.findings), *(c.verdict for c in self.cameras),
                      *(h.verdict for h in self.hosts)])

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data (``booth doctor --json``, ``GET /api/doctor``)."""
        return {
            "verdict": str(self.verdict), "created_at": self.created_at, "window_s": self.window_s,
            "backend": self.backend, "source": self.source,
            "findings": [_finding_dict(f) for f in self.findings],
            "cameras": [_camera_dict(c) for c in self.cameras],
            "hosts": [_host_dict(h) for h in self.hosts],
        }


def _finding_dict(finding: Finding) -> dict[str, str]:
    return {"severity": str(finding.severity), "check": finding.check, "detail": finding.detail, "fix": finding.fix}


def _camera_dict(camera: CameraCheck) -> dict[str, Any]:
    data = {key.name: getattr(camera, key.name) for key in dataclasses.fields(camera)}
    data["surface"] = dataclasses.asdict(camera.surface) if camera.surface is not None else None
    data["findings"] = [_finding_dict(f) for f in camera.findings]
    data["verdict"] = str(camera.verdict)
    return data


def _host_dict(host: HostCheck) -> dict[str, Any]:
    data = {key.name: getattr(host, key.name) for key in dataclasses.fields(host)}
    data["cameras"] = list(host.cameras)
    data["findings"] = [_finding_dict(f) for f in host.findings]
    data["verdict"] = str(host.verdict)
    return data


# --------------------------------------------------------------------------------------------
# Watching the streams


@dataclass(frozen=True, slots=True)
class _Sample:
    at_s: float  # monotonic
    streams: dict[str, StreamStatus]


@dataclass(slots=True)
class _Window:
    """What the streams did over the window, by serial."""

    fps: dict[str, float] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    incomplete: dict[str, int] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    offsets_ms: dict[str, float] = field(default_factory=dict)
    domains: dict[str, str] = field(default_factory=dict)
    temperatures: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


def _streams_now(backend: Any) -> dict[str, StreamStatus]:
    status = backend.status()
    if status is None:
        return {}
    return {serial: camera.stream for serial, camera in status.cameras.items() if camera.stream is not None}


def wait_until_streaming(backend: Any, serials: Sequence[str], timeout_s: float,
                         clock: Callable[[], float] = time.monotonic,
                         sleep: Callable[[float], None] = time.sleep) -> None:
    """Wait (at most ``timeout_s``) until every camera of ``serials`` that is listed streams settled frames
    and no camera was newly listed for LISTING_QUIET_S (DDS discovery lists cameras over a few seconds)."""
    deadline = clock() + timeout_s
    listed_before: set[str] = set()
    quiet_since = clock()
    while clock() < deadline:
        status = backend.status()
        cameras = status.cameras if status is not None else {}
        listed = {s for s in serials if (camera := cameras.get(s)) is not None and camera.listed}
        if listed != listed_before:
            listed_before, quiet_since = listed, clock()
        streaming = all((stream := cameras[s].stream) is not None and stream.state == StreamState.STREAMING
                        for s in listed)
        if listed == set(serials) and streaming:
            return
        if listed and streaming and clock() - quiet_since >= LISTING_QUIET_S:
            return
        sleep(SAMPLE_S)


def watch(backend: Any, window_s: float, clock: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep) -> _Window:
    """Read the streams' counters every SAMPLE_S for ``window_s`` seconds and summarise them."""
    samples = [_Sample(clock(), _streams_now(backend))]
    end = samples[0].at_s + window_s
    while (now := clock()) < end:
        sleep(min(SAMPLE_S, end - now))
        samples.append(_Sample(clock(), _streams_now(backend)))
    return _summarise(samples)


def _summarise(samples: Sequence[_Sample]) -> _Window:
    first, last = samples[0], samples[-1]
    window = _Window(seconds=last.at_s - first.at_s)
    for serial, end in last.streams.items():
        start = first.streams.get(serial)
        if start is None or window.seconds <= 0:
            continue
        window.fps[serial] = (end.framesets - start.framesets) / window.seconds
        window.dropped[serial] = end.dropped_frames - start.dropped_frames
        window.incomplete[serial] = end.skipped_framesets - start.skipped_framesets
        window.restarts[serial] = (end.restarts - start.restarts) + (end.replaced_readers - start.replaced_readers)
        if end.temperature_c is not None:
            window.temperatures[serial] = end.temperature_c
        offsets = {}
        for sample in samples:
            stream = sample.streams.get(serial)
            if (stream is not None and stream.last_stamp_ms is not None and stream.last_frame_s is not None
                    and stream.timestamp_domain in COMPARABLE_DOMAINS):
                offsets[stream.last_stamp_ms] = stream.last_frame_s * 1000.0 - stream.last_stamp_ms
        if offsets:
            window.offsets_ms[serial] = statistics.median(offsets.values())
        window.domains[serial] = end.timestamp_domain
    return window


# --------------------------------------------------------------------------------------------
# Examining


def baseline_of(name: str) -> float:
    """The stereo baseline (m) of a D4xx by its name (``"Intel RealSense D415"``); 50 mm (D43x) otherwise."""
    match = re.search(r"D4\d\d", name.upper())
    return BASELINES_M.get(match.group(0), DEFAULT_BASELINE_M) if match else DEFAULT_BASELINE_M


def _size(width: int, height: int) -> str:
    return f"{width}x{height}"


def _frame_sizes(frame: RGBDFrame | None) -> tuple[str, str]:
    if frame is None:
        return "", ""
    depth = _size(frame.depth_raw.shape[1], frame.depth_raw.shape[0])
    color = _size(frame.color_rgb.shape[1], frame.color_rgb.shape[0]) if frame.color_rgb is not None else ""
    return depth, color


def _latest(backend: CameraBackend, serial: str) -> RGBDFrame | None:
    try:
        return backend.latest_frame(serial)
    except CameraError:
        return None


def _frame_quality(frame: RGBDFrame | None, name: str) -> tuple[float | None, FlatSurface | None]:
    if frame is None:
        return None, None
    return fill_rate(frame.depth_raw), flat_surface(frame, baseline_of(name), np.random.default_rng(SURFACE_SEED))


def version_tuple(version: str) -> tuple[int, ...]:
    """``"05.16.00.01"`` -> ``(5, 16, 0, 1)`` (non-numeric parts end it)."""
    parts = []
    for part in version.split("."):
        if not part.isdigit():
            break
        parts.append(int(part))
    return tuple(parts)


@dataclass(frozen=True, slots=True)
class _Seen:
    """What one camera's listing says: name, firmware, recommended firmware, link, USB controller."""

    name: str = ""
    firmware: str = ""
    recommended: str = ""
    link: str = ""
    controller: str = ""
    listed: bool = False
    mode: str = ""


def _seen(status: Any, serial: str, simulated: str) -> _Seen:
    if status is None:
        return _Seen(link=simulated)
    camera = status.cameras.get(serial)
    device = status.enumeration.devices.get(serial)
    if device is None:
        return _Seen(listed=camera is not None and camera.listed, mode=camera.mode if camera is not None else "")
    connection = device.connection or "USB"
    link = "DDS" if device.controller == NETWORK or connection.upper() == "DDS" else (
        f"USB {device.info.usb_type}" if device.info.usb_type else connection)
    return _Seen(device.info.name, device.info.firmware, device.recommended_firmware, link, device.controller,
                 camera is not None and camera.listed, camera.mode if camera is not None else "")


def examine(backend: CameraBackend, window_s: float = WINDOW_S, link_mb_s: float = NETWORK_LINK_MB_S,
            settle_timeout_s: float = 0.0, source: str = "service",
            clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> DoctorReport:
    """Check the whole booth (module docstring). ``settle_timeout_s``: how long to wait first for the
    cameras to stream (a doctor that just opened them); ``link_mb_s``: what one host's network carries."""
    booth = backend.booth
    profile = getattr(backend, "profile", None) or capture_settings(booth).profile
    live = backend.name == "live" and hasattr(backend, "status")
    findings: list[Finding] = []
    if live:
        if settle_timeout_s > 0:
            wait_until_streaming(backend, booth.serials, settle_timeout_s, clock, sleep)
        window = watch(backend, window_s, clock, sleep)
        status = backend.status()
        if status is None:
            findings.append(Finding(Severity.FAIL, "camera process", "the camera process is not running",
                                    "it is restarted by the service; see the service's log if this persists"))
    else:
        window, status = _Window(), None
        findings.append(Finding(Severity.WARN, "booth", f"a simulated booth ({backend.name}): nothing streams, so "
                                "links, frame rates, drops, temperatures and clocks are not checked",
                                "run booth doctor on the live booth (booth serve without --playback)"))
    health = backend.health()
    serials = list(booth.serials) + sorted(set(health) - set(booth.serials))
    hosts = getattr(backend, "hosts", None)
    announced = hosts.announced() if hosts is not None else {}
    seen = {serial: _seen(status, serial, backend.name) for serial in serials}
    with ThreadPoolExecutor(WORKERS, thread_name_prefix="doctor") as pool:
        frames = dict(zip(serials, pool.map(lambda s: _latest(backend, s), serials), strict=True))
        quality = dict(zip(serials, pool.map(lambda s: _frame_quality(frames[s], seen[s].name), serials),
                           strict=True))
    cameras = []
    for serial in serials:
        host = hosts.host_of(serial, announced) if hosts is not None else booth.host_of(serial)
        camera = _camera_check(serial, booth, profile, health.get(serial), seen[serial], host, frames[serial],
                               quality[serial], window, live)
        cameras.append(dataclasses.replace(camera, findings=camera.findings + _host_mismatch(serial, hosts,
                                                                                           announced)))
    cameras_by_serial = {camera.serial: camera for camera in cameras}
    host_checks = _host_checks(cameras_by_serial, seen, profile, status, link_mb_s) if live else []
    findings += _firmware_mix(cameras)
    return DoctorReport(datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
                        round(window.seconds, 2), backend.name, source, tuple(cameras), tuple(host_checks),
                        tuple(findings))


def _host_mismatch(serial: str, hosts: Any, announced: Mapping[str, Any]) -> tuple[Finding, ...]:
    served = announced.get(serial)
    configured = hosts.configured_host(serial) if hosts is not None else None
    if served is None or not served.host or configured is None or served.host == configured:
        return ()
    return (Finding(Severity.WARN, "host", f"served by host {served.host}, where booth.toml [hosts] names "
                    f"{configured}", f"correct booth.toml [hosts] (it is used for reporting only): put {serial} "
                    f"under {served.host}"),)


def _camera_check(serial: str, booth: Any, profile: StreamProfile, health: CameraHealth | None, seen: _Seen,
                  host: str | None, frame: RGBDFrame | None, quality: tuple[float | None, FlatSurface | None],
                  window: _Window, live: bool) -> CameraCheck:
    row, col = booth.position_of(serial) if serial in booth.serials else (None, None)
    depth_size, color_size = _frame_sizes(frame)
    fill, surface = quality
    camera = CameraCheck(
        serial=serial, row=row, col=col, host=host, link=seen.link or ("DDS" if host else ""), name=seen.name,
        firmware=seen.firmware, recommended_firmware=seen.recommended,
        state=str(health.state) if health is not None else str(CameraState.DISCONNECTED),
        requested=f"{_size(profile.depth_width, profile.depth_height)} depth + "
                  f"{_size(profile.color_width, profile.color_height)} colour at {profile.fps} fps",
        depth_size=depth_size, color_size=color_size, fps=_rounded(window.fps.get(serial)),
        dropped_frames=window.dropped.get(serial, 0), incomplete_framesets=window.incomplete.get(serial, 0),
        restarts=window.restarts.get(serial, 0),
        temperature_c=window.temperatures.get(serial, health.temperature_c if health is not None else None),
        fill_rate=_rounded(fill, 3), surface=surface, clock_offset_ms=_rounded(window.offsets_ms.get(serial)),
        timestamp_domain=window.domains.get(serial, ""),
    )
    checks = camera_findings(camera, booth, profile, health, seen.mode, window.seconds, live)
    return dataclasses.replace(camera, findings=checks)


def _rounded(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(float(value), digits)


def camera_findings(camera: CameraCheck, booth: Any, profile: StreamProfile, health: CameraHealth | None,
                    mode: str, seconds: float, live: bool) -> tuple[Finding, ...]:
    """Every check of one camera (the module's thresholds) as findings; empty when all is well."""
    findings: list[Finding] = []
    if camera.serial not in booth.serials:
        findings.append(Finding(Severity.WARN, "booth.toml", "connected, but not in booth.toml",
                                "add it to booth.toml [[rows]] if it belongs to the booth, else unplug it"))
    connected = health is not None and health.connected
    if not connected:
        where = (f"check that host {camera.host} is on, on the booth's network, and its camera host runs "
                 f"(systemctl status 'booth-camera-host@*' on it)" if camera.host else
                 "check its USB cable and port (lsusb lists Intel devices as 8086:...)")
        findings.append(Finding(Severity.FAIL, "connection", health.detail if health is not None and health.detail
                                else "not connected", where))
        return tuple(findings)
    if camera.link.startswith("USB") and on_usb2(camera.link.removeprefix("USB ")):
        findings.append(Finding(Severity.FAIL, "link", f"on a {camera.link} link: too slow for "
                                f"{profile.depth_width}x{profile.depth_height} depth",
                                "plug it into a USB 3 port with a USB 3 cable, no USB 2 hub (lsusb -t shows 5000M)"))
    findings += _firmware_findings(camera)
    findings += _stream_findings(camera, profile, health, mode, seconds, live)
    findings += _depth_findings(camera)
    return tuple(findings)


def _firmware_findings(camera: CameraCheck) -> list[Finding]:
    if not camera.firmware or not camera.recommended_firmware:
        return []
    if version_tuple(camera.firmware) < version_tuple(camera.recommended_firmware):
        return [Finding(Severity.WARN, "firmware", f"firmware {camera.firmware}, older than the "
                        f"{camera.recommended_firmware} this SDK recommends",
                        f"update it: rs-fw-update -s {camera.serial} -f <image>, or the RealSense Viewer's "
                        "'Update Firmware'")]
    return []


def _throughput_fix(camera: CameraCheck) -> str:
    if camera.link == "DDS":
        return (f"host {camera.host or '(unnamed)'}'s network or CPU cannot keep up: serve fewer cameras from it, "
                "or lower booth.toml [capture] fps")
    return ("its USB controller is overloaded or its cable marginal: move it to another controller (lsusb -t), "
            "use a shorter or active USB 3 cable")


def _stream_findings(camera: CameraCheck, profile: StreamProfile, health: CameraHealth | None, mode: str,
                     seconds: float, live: bool) -> list[Finding]:
    findings: list[Finding] = []
    if health is not None and health.state in (CameraState.FAILED, CameraState.DISCONNECTED):
        findings.append(Finding(Severity.FAIL, "stream", health.detail or str(health.state),
                                health.action or "see the camera's health"))
        return findings
    if health is not None and health.state == CameraState.STARTING:
        findings.append(Finding(Severity.WARN, "stream", health.detail or "starting",
                                "wait a few seconds and check again; a camera that keeps starting is restarted"))
    if mode == "grouped":
        findings.append(Finding(Severity.WARN, "bandwidth plan", "started per capture: its USB controller cannot "
                                "carry every camera streaming", health.action if health is not None else ""))
    if not live:
        return findings
    wanted = (_size(profile.depth_width, profile.depth_height), _size(profile.color_width, profile.color_height))
    if camera.depth_size and (camera.depth_size, camera.color_size) != wanted:
        findings.append(Finding(Severity.FAIL, "profile", f"streams {camera.depth_size} depth and "
                                f"{camera.color_size or 'no'} colour where booth.toml asks {wanted[0]} and {wanted[1]}",
                                "check booth.toml [capture] and, over DDS, the camera host's --booth profile"))
    if camera.fps is not None and mode == "streaming":
        share = camera.fps / profile.fps
        if share < FPS_WARN:
            severity = Severity.FAIL if share < FPS_FAIL else Severity.WARN
            findings.append(Finding(severity, "frame rate", f"{camera.fps:.1f} fps measured over {seconds:.0f} s, "
                                    f"{profile.fps} asked", _throughput_fix(camera)))
    expected = profile.fps * seconds
    if expected > 0 and camera.dropped_frames > DROP_WARN * expected:
        findings.append(Finding(Severity.WARN, "drops", f"{camera.dropped_frames} frames dropped in {seconds:.0f} s",
                                _throughput_fix(camera)))
    if expected > 0 and camera.incomplete_framesets > DROP_WARN * expected:
        findings.append(Finding(Severity.WARN, "framesets", f"{camera.incomplete_framesets} framesets without depth "
                                f"or colour in {seconds:.0f} s", _throughput_fix(camera)))
    if camera.restarts:
        findings.append(Finding(Severity.WARN, "restarts", f"its stream was restarted {camera.restarts} time(s) "
                                "during the check", "see the service's log for why; replug it if this repeats"))
    findings += _temperature_findings(camera)
    return findings


def _temperature_findings(camera: CameraCheck) -> list[Finding]:
    temperature = camera.temperature_c
    if temperature is None or temperature < TEMPERATURE_WARN_C:
        return []
    severity = Severity.FAIL if temperature >= TEMPERATURE_FAIL_C else Severity.WARN
    effect = ("above 60 C the firmware halves the laser's power, then switches it off" if severity == Severity.FAIL
              else "depth drifts as a camera warms")
    return [Finding(severity, "temperature", f"{temperature:.1f} C: {effect}",
                    "free its vents, keep it out of the sun and away from lamps; check the booth's airflow")]


def _depth_findings(camera: CameraCheck) -> list[Finding]:
    findings: list[Finding] = []
    if camera.fill_rate is not None and camera.fill_rate < FILL_WARN:
        severity = Severity.FAIL if camera.fill_rate < FILL_FAIL else Severity.WARN
        findings.append(Finding(severity, "fill rate", f"{camera.fill_rate:.0%} of its depth pixels have a value",
                                "clean the lens; check that the emitter is on (booth.toml [capture] emitter) and "
                                "nothing is nearer than 0.3 m; sunlight and black or shiny surfaces leave holes"))
    surface = camera.surface
    if surface is not None and surface.subpixel_rms_px > SUBPIXEL_WARN_PX:
        findings.append(Finding(Severity.WARN, "flatness",
                                f"a flat surface {surface.depth_m:.2f} m away is {surface.rms_m * 1000:.1f} mm RMS "
                                f"off its plane ({surface.subpixel_rms_px:.2f} px subpixel RMS, a D4xx gives about "
                                f"0.08 px, {surface.expected_rms_m * 1000:.1f} mm there)",
                                "if that surface is a wall or the floor (not a curtain): run the on-chip calibration "
                                "(RealSense Viewer > On-Chip Calibration, or rs-self-calibration), clean the lens"))
    return findings


def _firmware_mix(cameras: Sequence[CameraCheck]) -> list[Finding]:
    versions: dict[str, list[str]] = {}
    for camera in cameras:
        if camera.firmware:
            versions.setdefault(camera.firmware, []).append(camera.serial)
    if len(versions) < 2:
        return []
    described = "; ".join(f"{version} on {len(serials)}" for version, serials in sorted(versions.items()))
    return [Finding(Severity.WARN, "firmware", f"the cameras run different firmware ({described})",
                    "update them all to one version (depth processing and hardware sync differ between versions)")]


# --------------------------------------------------------------------------------------------
# Hosts


def dds_frameset_mb(depth_width: int, depth_height: int, color_width: int, color_height: int) -> float:
    """MB one frameset takes over DDS (depth z16 + colour rgb8)."""
    depth_bytes, color_bytes = DDS_BYTES_PER_PIXEL
    return (depth_width * depth_height * depth_bytes + color_width * color_height * color_bytes) / 1e6


def _host_checks(cameras: Mapping[str, CameraCheck], seen: Mapping[str, _Seen], profile: StreamProfile,
                 status: Any, link_mb_s: float) -> list[HostCheck]:
    per_frameset_dds = dds_frameset_mb(profile.depth_width, profile.depth_height, profile.color_width,
                                       profile.color_height)
    groups: dict[tuple[str, str], list[str]] = {}
    for serial, camera in cameras.items():
        if camera.link == "DDS" or (camera.host and not seen[serial].controller):
            groups.setdefault((camera.host or "(unnamed DDS host)", "network"), []).append(serial)
        elif seen[serial].controller:
            groups.setdefault((serving_host_name(), seen[serial].controller), []).append(serial)
    budgets = {load.controller: load.budget_mb_s for load in status.plan.controllers} if status and status.plan else {}
    checks = []
    for (name, link), serials in groups.items():
        if link == "network":
            per_camera, budget = per_frameset_dds * profile.fps, link_mb_s
        else:
            per_camera, budget = camera_link_mb_s(profile), budgets.get(link)
        in_use = sum((cameras[s].fps or 0.0) * per_camera / profile.fps for s in serials)
        offsets = [cameras[s].clock_offset_ms for s in serials if cameras[s].clock_offset_ms is not None]
        check = HostCheck(name, link if link == "network" else f"USB controller {link}", tuple(serials),
                          round(per_camera * len(serials), 1), round(in_use, 1), budget,
                          round(statistics.median(offsets), 2) if offsets and link == "network" else None)
        checks.append(dataclasses.replace(check, findings=host_findings(check, cameras, profile)))
    return checks


def host_findings(host: HostCheck, cameras: Mapping[str, CameraCheck], profile: StreamProfile) -> tuple[Finding, ...]:
    """Every check of one host: reachable, bandwidth against its link, clock offset."""
    findings: list[Finding] = []
    connected = [s for s in host.cameras if cameras[s].state != str(CameraState.DISCONNECTED)]
    if host.link == "network" and not connected:
        findings.append(Finding(Severity.FAIL, "host", f"host {host.name} is not reachable: none of its cameras "
                                f"({', '.join(host.cameras)}) is listed",
                                f"check that {host.name} is on and on the booth's subnet, and that its camera host "
                                f"runs (journalctl -u 'booth-camera-host@*' on it); DDS ports must be open"))
        return tuple(findings)
    if host.budget_mb_s is not None and host.planned_mb_s > host.budget_mb_s:
        findings.append(Finding(Severity.FAIL, "bandwidth", f"its {len(host.cameras)} cameras need "
                                f"{host.planned_mb_s:.0f} MB/s at {profile.fps} fps; its link carries about "
                                f"{host.budget_mb_s:.0f} MB/s",
                                "move cameras to another host (one gigabit link: about 9, 3 or 1 cameras at 6, 15 or "
                                "30 fps) or lower booth.toml [capture] fps" if host.link == "network" else
                                "move cameras to another USB controller, or lower booth.toml [capture] fps"))
    elif host.budget_mb_s is not None and host.in_use_mb_s > BANDWIDTH_WARN * host.budget_mb_s:
        findings.append(Finding(Severity.WARN, "bandwidth", f"{host.in_use_mb_s:.0f} MB/s in use of about "
                                f"{host.budget_mb_s:.0f} MB/s: little headroom", "move a camera to another host"))
    if host.clock_offset_ms is not None and abs(host.clock_offset_ms) > CLOCK_WARN_MS:
        findings.append(Finding(Severity.WARN, "clock", f"its frames arrive {host.clock_offset_ms:+.0f} ms after "
                                "their timestamps (clock offset plus network latency)",
                                f"synchronise {host.name}'s clock with this PC's (chrony, or PTP); captures of the "
                                "still cube do not need it, but timestamps of different hosts disagree by this much"))
    return tuple(findings)


# --------------------------------------------------------------------------------------------
# Text


SYMBOLS = {"ok": "ok", "warn": "WARN", "fail": "FAIL"}


def format_report(report: Mapping[str, Any]) -> str:
    """A report (:meth:`DoctorReport.to_dict`, or ``GET /api/doctor``'s JSON) as the terminal shows it: a
    line per camera and host, then the findings with their fixes, worst first."""
    lines = [f"booth doctor: {SYMBOLS[report['verdict']]} ({report['backend']} booth, streams watched "
             f"{report['window_s']:.1f} s, {report['created_at']})", ""]
    lines.append(f"{'camera':<14} {'pos':<5} {'link':<18} {'firmware':<12} {'fps':>5} {'drop':>4} {'temp':>5} "
                 f"{'fill':>5} {'flat px':>7} verdict")
    for camera in report["cameras"]:
        position = f"{camera['row']}.{camera['col']}" if camera["row"] is not None else "-"
        link = f"{camera['link']} {camera['host']}" if camera["host"] else camera["link"]
        surface = camera["surface"]
        lines.append(f"{camera['serial']:<14} {position:<5} {link[:18]:<18} {camera['firmware'][:12]:<12} "
                     f"{_num(camera['fps'], 1):>5} {camera['dropped_frames']:>4} {_num(camera['temperature_c'], 1):>5} "
                     f"{_pct(camera['fill_rate']):>5} {_num(surface['subpixel_rms_px'] if surface else None, 2):>7} "
                     f"{SYMBOLS[camera['verdict']]}")
    if report["hosts"]:
        lines += ["", f"{'host':<28} {'link':<30} {'cameras':>7} {'MB/s used/planned/link':>24} "
                      f"{'clock ms':>9} verdict"]
        for host in report["hosts"]:
            budget = f"{host['budget_mb_s']:.0f}" if host["budget_mb_s"] is not None else "?"
            rates = f"{host['in_use_mb_s']:.0f}/{host['planned_mb_s']:.0f}/{budget}"
            lines.append(f"{host['name'][:28]:<28} {host['link'][:30]:<30} {len(host['cameras']):>7} {rates:>24} "
                         f"{_num(host['clock_offset_ms'], 1):>9} {SYMBOLS[host['verdict']]}")
    problems = ([("", f) for f in report["findings"]]
                + [(f"camera {c['serial']}: ", f) for c in report["cameras"] for f in c["findings"]]
                + [(f"host {h['name']}: ", f) for h in report["hosts"] for f in h["findings"]])
    if not problems:
        return "\n".join([*lines, "", "no findings: every camera streams as asked"])
    lines += ["", "findings:"]
    for subject, finding in sorted(problems, key=lambda item: -SEVERITY_ORDER[Severity(item[1]["severity"])]):
        lines.append(f"  {SYMBOLS[finding['severity']]:<4} {subject}{finding['check']}: {finding['detail']}")
        if finding["fix"]:
            lines.append(f"       fix: {finding['fix']}")
    return "\n".join(lines)


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"

"""The live backend without devices: planning, error mapping, reset cap and replug tracking as pure
code; the camera process (CameraServer) and its supervision with pyrealsense2 faked at its boundary.

``fake_rs(FakeBooth(...))`` builds an object with the attributes of the ``pyrealsense2`` module that
the live backend uses (context, config, pipeline, stream, format, option, camera_info,
rs400_visual_preset). It is injected as the backend's ``rs_loader`` (a picklable partial), so it runs
inside the real spawned camera process; nothing of ours is monkeypatched. Its pipelines have no
``wait_for_frames``: calling the raising wait would fail every test.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cameras.booth_config import BoothConfig
from cameras.errors import (
    CameraConfigError,
    CameraDeviceError,
    CameraError,
    CameraProcessError,
    CameraUnavailableError,
    FrameTimeoutError,
)
from cameras.interface import CameraState, CaptureSettings, Fault, FaultKind, StreamProfile, register_backend
from cameras.live import (
    CameraServer,
    DeviceTracker,
    LiveBackend,
    LiveTiming,
    ResetPolicy,
    SdkFailure,
    SyncRole,
    Watchdog,
    burst_call_budget_s,
    classify_sdk_error,
    map_devices,
    map_sdk_error,
    plan_groups,
    reset_worthy,
)
from cameras.recording import Recording

# --------------------------------------------------------------------------------------------
# The fake SDK

FAKE_SIZE = (424, 240)  # width, height of both fake streams
FAKE_PROFILE = StreamProfile(*FAKE_SIZE, *FAKE_SIZE, fps=30, depth_units_m=0.001)
FAKE_DEPTH_SCALE = 0.001
FAKE_TEMPERATURE_C = 41.5
FRAME_INTERVAL_MS = 1000.0 / 30
BOOTH_SERIALS = ("213622070101", "213622070102", "213622070103", "213622070104")
UNKNOWN_SERIAL = "999999999999"
COLOR_FROM_DEPTH = np.array(
    [[1.0, 0.0, 0.0, 0.015], [0.0, 1.0, 0.0, 0.0002], [0.0, 0.0, 1.0, -0.0001], [0.0, 0.0, 0.0, 1.0]]
)


class Token(str):
    """An SDK enum value: ``str(rs.option.depth_units)`` is ``"option.depth_units"``."""


def _tokens(kind: str, names: str) -> SimpleNamespace:
    return SimpleNamespace(**{name: Token(f"{kind}.{name}") for name in names.split()})


@dataclass(frozen=True)
class FakeBooth:
    """What the fake SDK's USB bus holds and how its devices misbehave.

    ``faults`` apply on every burst (VANISH unplugs the camera for good after ``after_frames``);
    ``usb_state`` is a JSON file ``{"unplugged": [...], "incomplete": [...]}`` read on every
    enumeration, so a test can unplug and replug a camera in the running camera process;
    ``reset_log`` gets one line per ``hardware_reset``; ``hang_on_stop`` cameras never return from
    ``pipeline.stop()``; ``crash_on_start`` cameras kill the process in ``pipeline.start()``;
    ``start_errors`` maps a serial to the RuntimeError message its start raises.
    """

    serials: tuple[str, ...] = BOOTH_SERIALS
    faults: tuple[Fault, ...] = ()
    usb_state: str | None = None
    reset_log: str | None = None
    hang_on_stop: tuple[str, ...] = ()
    crash_on_start: tuple[str, ...] = ()
    start_errors: tuple[tuple[str, str], ...] = ()


def fake_images(serial: str) -> tuple[np.ndarray, np.ndarray]:
    """Depth (uint16) and colour (uint8 RGB) images that differ per camera."""
    width, height = FAKE_SIZE
    seed = int(serial[-4:])
    depth = (800 + seed % 97 + np.add.outer(np.arange(height), np.arange(width)) % 200).astype(np.uint16)
    color = np.zeros((height, width, 3), dtype=np.uint8)
    color[..., 1] = (seed * 7) % 256
    color[..., 0] = np.arange(width, dtype=np.uint8)[None, :]
    return depth, color


class FakeFrame:
    def __init__(self, image: np.ndarray, stamp_ms: float, number: int) -> None:
        self.image, self.stamp_ms, self.number = image, stamp_ms, number

    def get_data(self) -> np.ndarray:
        return self.image

    def get_timestamp(self) -> float:
        return self.stamp_ms

    def get_frame_number(self) -> int:
        return self.number

    def get_frame_timestamp_domain(self) -> Token:
        return Token("timestamp_domain.hardware_clock")


class FakeFrameset:
    def __init__(self, depth: FakeFrame, color: FakeFrame) -> None:
        self.depth, self.color = depth, color

    def get_depth_frame(self) -> FakeFrame:
        return self.depth

    def get_color_frame(self) -> FakeFrame:
        return self.color


class FakeStreamProfile:
    def __init__(self, kind: str) -> None:
        self.kind = kind

    def as_video_stream_profile(self) -> FakeStreamProfile:
        return self

    def get_intrinsics(self) -> SimpleNamespace:
        width, height = FAKE_SIZE
        model = "brown_conrady" if self.kind == "depth" else "inverse_brown_conrady"
        return SimpleNamespace(
            width=width,
            height=height,
            fx=300.0,
            fy=301.0,
            ppx=width / 2,
            ppy=height / 2,
            model=Token(f"distortion.{model}"),
            coeffs=[0.01, -0.02, 0.0, 0.0, 0.001],
        )

    def get_extrinsics_to(self, other: FakeStreamProfile) -> SimpleNamespace:
        matrix = COLOR_FROM_DEPTH if (self.kind, other.kind) == ("depth", "color") else np.eye(4)
        return SimpleNamespace(rotation=matrix[:3, :3].T.ravel().tolist(), translation=matrix[:3, 3].tolist())

    def fps(self) -> int:
        return 30


class FakePipelineProfile:
    def get_stream(self, stream: Token) -> FakeStreamProfile:
        return FakeStreamProfile(stream.rsplit(".", 1)[-1])


class FakeSensor:
    def __init__(self, rs: FakeRealSense, serial: str, kind: str) -> None:
        self.rs, self.serial, self.kind = rs, serial, kind

    def is_depth_sensor(self) -> bool:
        return self.kind == "depth"

    def is_color_sensor(self) -> bool:
        return self.kind == "color"

    def supports(self, option: Token) -> bool:
        return option in vars(self.rs.option).values()

    def set_option(self, option: Token, value: float) -> None:
        self.rs.options_set.append((self.serial, option.rsplit(".", 1)[-1], value))

    def get_option(self, option: Token) -> float:
        return FAKE_TEMPERATURE_C

    def as_depth_sensor(self) -> FakeSensor:
        return self

    def get_depth_scale(self) -> float:
        return FAKE_DEPTH_SCALE


class FakeDevice:
    def __init__(self, rs: FakeRealSense, serial: str, complete: bool) -> None:
        self.rs, self.serial, self.complete = rs, serial, complete
        self.sensors = [FakeSensor(rs, serial, "depth")] + ([FakeSensor(rs, serial, "color")] if complete else [])

    def get_info(self, key: Token) -> str:
        values = {
            "serial_number": self.serial,
            "name": "Intel RealSense D415",
            "firmware_version": "05.16.00.01",
            "product_id": "0AD3",
            "usb_type_descriptor": "3.2",
        }
        return values[key.rsplit(".", 1)[-1]]

    def supports(self, key: Token) -> bool:
        return True

    def query_sensors(self) -> list[FakeSensor]:
        return self.sensors

    def first_depth_sensor(self) -> FakeSensor:
        return self.sensors[0]

    def hardware_reset(self) -> None:
        self.rs.resets.append(self.serial)
        if self.rs.spec.reset_log:
            with open(self.rs.spec.reset_log, "a", encoding="utf-8") as log:
                log.write(self.serial + "\n")


class FakeContext:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def query_devices(self) -> list[FakeDevice]:
        unplugged, incomplete = set(self.rs.unplugged), set()
        if self.rs.spec.usb_state and os.path.exists(self.rs.spec.usb_state):
            with open(self.rs.spec.usb_state, encoding="utf-8") as state:
                usb = json.load(state)
            unplugged |= set(usb.get("unplugged", ()))
            incomplete = set(usb.get("incomplete", ()))
        missing = {f.serial for f in self.rs.spec.faults if f.kind == FaultKind.MISSING}
        return [
            FakeDevice(self.rs, serial, serial not in incomplete)
            for serial in self.rs.spec.serials
            if serial not in unplugged | missing
        ]


class FakeConfig:
    def __init__(self) -> None:
        self.serial = ""
        self.streams: list[tuple[str, int, int, str, int]] = []

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(self, stream: Token, width: int, height: int, fmt: Token, fps: int) -> None:
        self.streams.append((stream, width, height, fmt, fps))


class FakePipeline:
    """An rs.pipeline: start, try_wait_for_frames, stop. Deliberately without wait_for_frames."""

    def __init__(self, rs: FakeRealSense, context: FakeContext) -> None:
        self.rs, self.context = rs, context
        self.serial = ""
        self.delivered = 0

    def start(self, config: FakeConfig) -> FakePipelineProfile:
        serial = config.serial
        self.rs.calls.append(("start", serial))
        if serial in self.rs.spec.crash_on_start:
            os._exit(139)  # librealsense segfaulting in start()
        errors = dict(self.rs.spec.start_errors)
        if serial in errors:
            raise RuntimeError(errors[serial])
        if serial not in {d.serial for d in self.context.query_devices()}:
            raise RuntimeError("No device connected")
        if any((width, height) != FAKE_SIZE for _, width, height, _, _ in config.streams):
            raise RuntimeError("Couldn't resolve requests")
        self.serial = serial
        return FakePipelineProfile()

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, FakeFrameset | None]:
        fault = next((f for f in self.rs.spec.faults if f.serial == self.serial), None)
        if fault is not None and self.delivered >= fault.after_frames:
            if fault.kind == FaultKind.VANISH:
                self.rs.unplugged.add(self.serial)
            return False, None
        if self.serial not in {d.serial for d in self.context.query_devices()}:
            return False, None  # unplugged through the usb_state file
        depth, color = fake_images(self.serial)
        stamp = 1000.0 + FRAME_INTERVAL_MS * self.delivered
        number = 100 + self.delivered
        self.delivered += 1
        return True, FakeFrameset(FakeFrame(depth, stamp, number), FakeFrame(color, stamp + 0.5, number))

    def stop(self) -> None:
        self.rs.calls.append(("stop", self.serial))
        if self.serial in self.rs.spec.hang_on_stop:
            threading.Event().wait()  # librealsense's stop() deadlock: only the supervisor's kill ends it


class FakeRealSense:
    """The part of the pyrealsense2 module the live backend uses."""

    def __init__(self, spec: FakeBooth) -> None:
        self.spec = spec
        self.stream = _tokens("stream", "depth color")
        self.format = _tokens("format", "z16 rgb8")
        self.option = _tokens(
            "option", "depth_units visual_preset emitter_enabled inter_cam_sync_mode asic_temperature"
        )
        self.camera_info = _tokens("camera_info", "serial_number name firmware_version product_id usb_type_descriptor")
        self.rs400_visual_preset = SimpleNamespace(custom=0, default=1, hand=2, high_accuracy=3, high_density=4)
        self.unplugged: set[str] = set()
        self.calls: list[tuple[str, str]] = []
        self.options_set: list[tuple[str, str, float]] = []
        self.resets: list[str] = []

    def context(self) -> FakeContext:
        return FakeContext(self)

    def config(self) -> FakeConfig:
        return FakeConfig()

    def pipeline(self, context: FakeContext) -> FakePipeline:
        return FakePipeline(self, context)


def fake_rs(spec: FakeBooth) -> FakeRealSense:
    """The rs_loader of the tests: ``functools.partial(fake_rs, spec)`` pickles into the camera process."""
    return FakeRealSense(spec)


def no_sdk() -> Any:
    raise ImportError("No module named 'pyrealsense2'")


# --------------------------------------------------------------------------------------------
# Helpers

QUICK_TIMING = LiveTiming(
    frame_timeout_s=0.5,
    start_timeout_s=1.0,
    stop_timeout_s=0.5,
    enumerate_timeout_s=5.0,
    ipc_margin_s=0.5,
    kill_grace_s=1.0,
    replug_settle_s=0.0,
)


class FakeClock:
    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def booth_of(serials: tuple[str, ...] = BOOTH_SERIALS) -> BoothConfig:
    return BoothConfig(rows=(serials,), reference=serials[0])


def settings(group_size: int = 1, hardware_sync: bool = False, max_resets_per_day: int = 3) -> CaptureSettings:
    return CaptureSettings(
        frames=2,
        group_size=group_size,
        hardware_sync=hardware_sync,
        frame_timeout_s=QUICK_TIMING.frame_timeout_s,
        warmup_frames=1,
        max_resets_per_day=max_resets_per_day,
        profile=FAKE_PROFILE,
    )


def live_backend(
    spec: FakeBooth,
    booth: BoothConfig | None = None,
    capture: CaptureSettings | None = None,
    timing: LiveTiming = QUICK_TIMING,
    clock: FakeClock | None = None,
) -> LiveBackend:
    return LiveBackend(
        booth or booth_of(),
        capture or settings(),
        rs_loader=functools.partial(fake_rs, spec),
        timing=timing,
        clock=clock or time.monotonic,
    )


@dataclass
class Events:
    seen: list[tuple[Any, ...]] = field(default_factory=list)

    def __call__(self, *event: Any) -> None:
        self.seen.append(event)

    def results(self) -> dict[str, Any]:
        return {event[1]: event[2] for event in self.seen if event[0] == "result"}

    def kinds(self) -> list[tuple[str, str]]:
        return [(event[0], event[1]) for event in self.seen if event[0] != "tick"]


def server_capture(spec: FakeBooth, serials: tuple[str, ...], sync: bool = False) -> tuple[FakeRealSense, Events]:
    rs = fake_rs(spec)
    events = Events()
    group = plan_groups(serials, len(serials), sync)[0]
    CameraServer(rs).handle("capture", (group, 2, FAKE_PROFILE, 1, 0.5), events)
    return rs, events


# --------------------------------------------------------------------------------------------
# Planning and mapping


def test_groups_keep_booth_order_and_size() -> None:
    groups = plan_groups(list("abcde"), 2, hardware_sync=False)

    assert [g.serials for g in groups] == [("a", "b"), ("c", "d"), ("e",)]
    assert all(role == SyncRole.DEFAULT for g in groups for role in g.roles)


def test_hardware_sync_makes_one_master_per_group_and_leaves_single_cameras_free() -> None:
    groups = plan_groups(list("abcde"), 3, hardware_sync=True)

    assert [g.roles for g in groups] == [
        (SyncRole.MASTER, SyncRole.SLAVE, SyncRole.SLAVE),
        (SyncRole.MASTER, SyncRole.SLAVE),
    ]
    assert plan_groups(["a"], 3, hardware_sync=True)[0].roles == (SyncRole.DEFAULT,)
    with pytest.raises(ValueError, match="group_size"):
        plan_groups(["a"], 0, hardware_sync=False)


def test_device_map_names_missing_and_unknown_cameras_by_serial() -> None:
    booth = BoothConfig(rows=(("a1", "a2"), ("b1", "b2")), reference="a1")

    mapped = map_devices(booth, ["b2", "zz", "a1"])

    assert mapped.positions == {"a1": (1, 1), "b2": (2, 2)}
    assert mapped.missing == ("a2", "b1")
    assert mapped.unknown == ("zz",)
    assert "missing: a2, b1" in mapped.describe() and "not in booth.toml: zz" in mapped.describe()


def test_timeouts_bound_every_silence_and_the_worst_case_burst() -> None:
    timing = LiveTiming(frame_timeout_s=2.0, start_timeout_s=10.0, stop_timeout_s=5.0, ipc_margin_s=2.0)

    assert timing.message_timeout_s == 12.0
    assert burst_call_budget_s(timing, cameras=2, frames=4) == 2 * (10.0 + 4 * 2.0 + 5.0)


# --------------------------------------------------------------------------------------------
# Error mapping


@pytest.mark.parametrize(
    ("message", "kind", "error_type"),
    [
        ("Frame didn't arrive within 5000", SdkFailure.TIMEOUT, FrameTimeoutError),
        ("xioctl(VIDIOC_S_FMT) failed Last Error: Device or resource busy", SdkFailure.BUSY, CameraUnavailableError),
        ("failed to set power state", SdkFailure.BUSY, CameraUnavailableError),
        ("get_xu(id=2) failed! Last Error: No such device", SdkFailure.DISCONNECTED, CameraUnavailableError),
        ("No device connected", SdkFailure.DISCONNECTED, CameraUnavailableError),
        ("Couldn't resolve requests", SdkFailure.UNSUPPORTED, CameraConfigError),
        ("object doesn't support option #31", SdkFailure.UNSUPPORTED, CameraConfigError),
        ("hwmon command 0x80 failed", SdkFailure.OTHER, CameraDeviceError),
    ],
)
def test_sdk_errors_map_to_camera_errors_naming_the_serial(
    message: str, kind: SdkFailure, error_type: type[CameraDeviceError]
) -> None:
    sdk_error = RuntimeError(message)

    mapped = map_sdk_error("213622070102", sdk_error, "start")

    assert classify_sdk_error(sdk_error) == kind
    assert type(mapped) is error_type
    assert mapped.serial == "213622070102" and "213622070102" in str(mapped) and message in str(mapped)
    assert mapped.__cause__ is sdk_error


def test_only_listed_cameras_that_did_not_refuse_the_profile_are_reset() -> None:
    assert reset_worthy(FrameTimeoutError("a", "no frame"), enumerated=True)
    assert not reset_worthy(FrameTimeoutError("a", "no frame"), enumerated=False)
    assert not reset_worthy(CameraConfigError("a", "Couldn't resolve requests"), enumerated=True)


# --------------------------------------------------------------------------------------------
# Reset policy and replug tracking


def test_one_reset_per_failure_until_a_good_burst() -> None:
    policy = ResetPolicy(max_per_day=5, clock=FakeClock())

    assert policy.claim("a")
    assert not policy.claim("a"), "a second reset within the same failure"
    assert policy.claim("b"), "the cap is per camera"
    policy.succeeded("a")
    assert policy.claim("a")
    assert policy.resets_today("a") == 2


def test_resets_are_capped_per_day_and_the_window_slides() -> None:
    clock = FakeClock()
    policy = ResetPolicy(max_per_day=2, clock=clock)
    for _ in range(2):
        assert policy.claim("a")
        policy.succeeded("a")
        clock.now += 3600

    assert not policy.claim("a"), "third reset within 24 h"
    clock.now += 86_400 - 2 * 3600 + 1
    assert policy.claim("a"), "the first reset has left the 24 h window"


def test_a_replugged_camera_is_used_once_complete_and_settled() -> None:
    clock = FakeClock()
    tracker = DeviceTracker(settle_s=3.0, clock=clock)
    tracker.update({"a": True, "b": True})
    assert tracker.usable("a"), "cameras present at start are settled"

    tracker.update({"b": True})
    assert not tracker.usable("a") and tracker.why_not("a") == "not connected"
    tracker.update({"a": False, "b": True})
    assert "re-enumerating" in tracker.why_not("a")
    tracker.update({"a": True, "b": True})
    assert not tracker.usable("a") and "reappeared" in tracker.why_not("a")
    clock.now += 3.0
    assert tracker.usable("a") and tracker.why_not("a") == ""

    tracker.forget("b")  # a hardware reset was issued
    tracker.update({"a": True, "b": True})
    assert not tracker.usable("b")


# --------------------------------------------------------------------------------------------
# The camera process's SDK side, in this process


def test_a_group_starts_one_at_a_time_with_sync_roles_and_stops_after_its_burst() -> None:
    serials = BOOTH_SERIALS[:3]

    rs, events = server_capture(FakeBooth(), serials, sync=True)

    kinds = events.kinds()
    assert kinds[:3] == [("started", s) for s in serials], "every pipeline started before any frame is taken"
    assert kinds[-3:] == [("stopped", s) for s in serials]
    assert [call for call in rs.calls if call[0] == "start"] == [("start", s) for s in serials]
    sync = [(serial, value) for serial, option, value in rs.options_set if option == "inter_cam_sync_mode"]
    assert sync == [(serials[0], 1.0), (serials[1], 2.0), (serials[2], 2.0)]
    assert (serials[0], "depth_units", FAKE_DEPTH_SCALE) in rs.options_set
    assert (serials[0], "emitter_enabled", 1.0) in rs.options_set


def test_a_burst_is_a_recording_with_the_device_calibration() -> None:
    serial = BOOTH_SERIALS[0]

    _, events = server_capture(FakeBooth(), (serial,))

    recording = events.results()[serial]
    assert isinstance(recording, Recording)
    depth, color = fake_images(serial)
    assert recording.serial == serial and recording.depth_scale == FAKE_DEPTH_SCALE
    assert len(recording.depth.images) == 2, "the warm-up frame is dropped"
    assert np.array_equal(recording.depth.images[0], depth) and np.array_equal(recording.color.images[0], color)
    assert recording.depth.frame_numbers == (101, 102)
    assert recording.depth_intrinsics.width == FAKE_SIZE[0]
    assert np.allclose(recording.color_from_depth, COLOR_FROM_DEPTH)
    stats = next(event[3] for event in events.seen if event[0] == "result")
    assert stats.temperature_c == FAKE_TEMPERATURE_C and stats.dropped_frames == 0


def test_an_unplug_mid_burst_and_a_frame_timeout_name_their_cameras_and_spare_the_others() -> None:
    vanish, stall, fine = BOOTH_SERIALS[:3]
    spec = FakeBooth(
        faults=(Fault(vanish, FaultKind.VANISH, after_frames=2), Fault(stall, FaultKind.TIMEOUT, after_frames=1))
    )

    _, events = server_capture(spec, (vanish, stall, fine))

    results = events.results()
    assert isinstance(results[vanish], CameraUnavailableError) and "unplugged during the burst" in str(results[vanish])
    assert isinstance(results[stall], FrameTimeoutError) and stall in str(results[stall])
    assert isinstance(results[fine], Recording)
    assert [s for kind, s in events.kinds() if kind == "stopped"] == [vanish, stall, fine]


def test_start_failures_are_mapped_per_camera() -> None:
    busy, fine = BOOTH_SERIALS[:2]
    spec = FakeBooth(start_errors=((busy, "xioctl(VIDIOC_S_FMT) failed Last Error: Device or resource busy"),))

    _, events = server_capture(spec, (busy, fine))
    results = events.results()
    assert isinstance(results[busy], CameraUnavailableError) and "busy" in str(results[busy])
    assert isinstance(results[fine], Recording)

    rs = fake_rs(FakeBooth())
    events = Events()
    wrong = StreamProfile(1280, 720, 1280, 720)
    CameraServer(rs).handle("capture", (plan_groups([fine], 1, False)[0], 2, wrong, 0, 0.5), events)
    assert isinstance(events.results()[fine], CameraConfigError)
    events = Events()
    preset = StreamProfile(*FAKE_SIZE, *FAKE_SIZE, visual_preset="no_such_preset")
    CameraServer(rs).handle("capture", (plan_groups([fine], 1, False)[0], 2, preset, 0, 0.5), events)
    assert "no_such_preset" in str(events.results()[fine])


def test_enumeration_reports_incomplete_devices(tmp_path: Path) -> None:
    usb = tmp_path / "usb.json"
    usb.write_text(json.dumps({"unplugged": [BOOTH_SERIALS[0]], "incomplete": [BOOTH_SERIALS[1]]}))

    listed = CameraServer(fake_rs(FakeBooth(usb_state=str(usb)))).handle("enumerate", (), Events())

    complete = {info.serial: ok for info, ok in listed}
    assert complete == {BOOTH_SERIALS[1]: False, BOOTH_SERIALS[2]: True, BOOTH_SERIALS[3]: True}


# --------------------------------------------------------------------------------------------
# Supervision: the real spawned camera process, with the fake SDK inside


def test_live_backend_lists_maps_captures_and_reports_health() -> None:
    spec = FakeBooth(serials=(*BOOTH_SERIALS[1:], UNKNOWN_SERIAL))
    backend = register_backend(live_backend(spec, capture=settings(group_size=2)))
    try:
        backend.open()
        assert [d.serial for d in backend.list_devices()] == [*BOOTH_SERIALS[1:], UNKNOWN_SERIAL]
        mapped = backend.device_map()
        assert mapped.missing == (BOOTH_SERIALS[0],) and mapped.unknown == (UNKNOWN_SERIAL,)

        results = {r.serial: r for r in backend.capture(1, 2).results}

        assert isinstance(results[BOOTH_SERIALS[0]].error, CameraUnavailableError)
        assert all(results[s].recording is not None for s in BOOTH_SERIALS[1:])
        health = backend.health()
        assert health[BOOTH_SERIALS[1]].state == CameraState.READY
        assert health[BOOTH_SERIALS[1]].temperature_c == FAKE_TEMPERATURE_C
        assert health[BOOTH_SERIALS[1]].last_frame_time_s is not None
        assert health[BOOTH_SERIALS[0]].state == CameraState.DISCONNECTED
        assert "not in booth.toml" in health[UNKNOWN_SERIAL].detail
    finally:
        backend.close()
        backend.close()
    assert not backend.supervisor.alive()


def test_a_crash_in_start_costs_only_that_camera_and_the_process_is_restarted() -> None:
    crasher = BOOTH_SERIALS[1]
    backend = live_backend(FakeBooth(crash_on_start=(crasher,)))
    try:
        backend.open()
        results = {r.serial: r for r in backend.capture(1, 2).results}
    finally:
        backend.close()

    assert isinstance(results[crasher].error, CameraProcessError)
    assert "crashed" in str(results[crasher].error)
    assert all(results[s].recording is not None for s in BOOTH_SERIALS if s != crasher)
    assert backend.supervisor.starts >= 2


def test_a_deadlocked_stop_keeps_the_frames_and_the_process_is_replaced() -> None:
    hanger = BOOTH_SERIALS[0]
    backend = live_backend(FakeBooth(hang_on_stop=(hanger,)))
    try:
        backend.open()
        results = {r.serial: r for r in backend.capture(1, 2).results}
    finally:
        backend.close()

    assert all(results[s].recording is not None for s in BOOTH_SERIALS), "the burst was complete before stop()"
    # the hang was detected by the supervisor's own timeouts (no elapsed time is asserted: CI is loaded)
    assert any("hung" in failure for failure in backend.supervisor.failures)


def test_the_watchdog_restarts_a_dead_camera_process() -> None:
    backend = live_backend(FakeBooth())
    try:
        backend.open()
        supervisor = backend.supervisor
        assert supervisor.check()
        first = supervisor.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)

        assert not supervisor.check()
        assert supervisor.alive() and supervisor.pid != first

        restarted = threading.Event()
        watchdog = Watchdog(supervisor, interval_s=0.05, on_restart=restarted.set)
        watchdog.start()
        try:
            os.kill(supervisor.pid, signal.SIGKILL)
            assert restarted.wait(timeout=20), "the watchdog did not restart the process"
        finally:
            watchdog.stop()
        assert len(backend.list_devices()) == len(BOOTH_SERIALS)
    finally:
        backend.close()


def test_unplug_replug_and_one_capped_reset_per_failure(tmp_path: Path) -> None:
    usb, resets = tmp_path / "usb.json", tmp_path / "resets.log"
    plug, stall = BOOTH_SERIALS[0], BOOTH_SERIALS[1]
    clock = FakeClock()
    settle = LiveTiming(
        frame_timeout_s=0.5, start_timeout_s=1.0, stop_timeout_s=0.5, ipc_margin_s=0.5, replug_settle_s=3.0
    )
    spec = FakeBooth(usb_state=str(usb), reset_log=str(resets), faults=(Fault(stall, FaultKind.TIMEOUT),))
    backend = live_backend(spec, timing=settle, clock=clock, capture=settings(group_size=4, max_resets_per_day=1))

    def capture() -> dict[str, Any]:
        return {r.serial: r.error or r.recording for r in backend.capture(1, 2).results}

    try:
        backend.open()
        first = capture()
        assert isinstance(first[stall], FrameTimeoutError) and "hardware reset issued" in str(first[stall])
        assert isinstance(first[plug], Recording)

        usb.write_text(json.dumps({"unplugged": [plug]}))
        second = capture()
        assert isinstance(second[plug], CameraUnavailableError) and "not connected" in str(second[plug])
        assert "hardware reset" not in str(second[stall]), "one reset per failure"
        assert backend.health()[plug].state == CameraState.DISCONNECTED

        usb.write_text(json.dumps({"incomplete": [plug]}))
        assert "re-enumerating" in str(capture()[plug])
        usb.write_text(json.dumps({}))
        assert "reappeared" in str(capture()[plug])
        clock.now += 3.0
        assert isinstance(capture()[plug], Recording)
    finally:
        backend.close()
    assert resets.read_text().split() == [stall]


def test_capture_before_open_and_a_missing_sdk_are_errors() -> None:
    backend = live_backend(FakeBooth())
    with pytest.raises(CameraError, match="before open"):
        backend.capture(1, 2)

    broken = LiveBackend(booth_of(), settings(), rs_loader=no_sdk, timing=QUICK_TIMING)
    try:
        with pytest.raises(CameraError, match="cannot load the SDK"):
            broken.open()
    finally:
        broken.close()


def test_the_real_sdk_in_the_camera_process_reports_every_camera_missing_without_devices() -> None:
    backend = LiveBackend(booth_of(), settings(), timing=QUICK_TIMING)  # the default rs_loader: pyrealsense2
    try:
        backend.open()
        if backend.list_devices():
            pytest.skip("RealSense devices are attached; tests/hardware covers them")
        assert backend.device_map().missing == BOOTH_SERIALS
        results = list(backend.capture(1, 1).results)
        assert {r.serial for r in results} == set(BOOTH_SERIALS)
        assert all(isinstance(r.error, CameraUnavailableError) for r in results)
        assert all(h.state == CameraState.DISCONNECTED for h in backend.health().values())
    finally:
        backend.close()

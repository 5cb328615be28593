"""The live backend without devices: planning, error mapping, the reset cap, replug tracking and
exposure settling as pure code; the camera process (CameraServer, its streams and its manager)
in this process and supervised in the real spawned process, with pyrealsense2 faked at its
boundary (``tests/cameras/fake_realsense.py``: the failure shapes the real SDK over DDS cannot
produce). Nothing of ours is monkeypatched. Waits poll for an outcome with a generous deadline;
no test asserts an elapsed time.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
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
from cameras.interface import CameraState, CaptureSettings, StreamProfile, register_backend
from cameras.live import (
    CameraServer,
    DeviceTracker,
    LiveBackend,
    LiveTiming,
    ProblemKind,
    ResetPolicy,
    SdkFailure,
    StreamRequest,
    SyncRole,
    Watchdog,
    camera_link_mb_s,
    classify_sdk_error,
    map_devices,
    map_sdk_error,
    plan_bandwidth,
    plan_groups,
    usb_controller_of,
)
from cameras.live.plan import NETWORK
from cameras.live.streams import ExposureSettle, StreamState
from cameras.live.supervisor import faulted
from cameras.recording import Recording
from tests.cameras.fake_realsense import (
    BOOTH_SERIALS,
    COLOR_FROM_DEPTH,
    EXPOSURE_STEPS,
    FAKE_DEPTH_SCALE,
    FAKE_SIZE,
    FAKE_TEMPERATURE_C,
    FakeBooth,
    fake_images,
    fake_rs,
    no_sdk,
    write_state,
)

UNKNOWN_SERIAL = "999999999999"
FAKE_PROFILE = StreamProfile(*FAKE_SIZE, *FAKE_SIZE, fps=30, depth_units_m=0.001)
WARMUP_FRAMES = 3
DEADLINE_S = 30.0  # every wait for an outcome; generous: the machine is shared and loaded
QUICK_TIMING = LiveTiming(
    frame_timeout_s=0.5,
    start_timeout_s=2.0,
    stop_timeout_s=0.5,
    enumerate_timeout_s=5.0,
    ipc_margin_s=5.0,  # a loaded test machine answers slowly; this bounds hang detection only
    kill_grace_s=1.0,
    replug_settle_s=0.0,
    poll_s=0.1,
    monitor_s=0.2,
    stall_s=1.0,
    busy_retry_s=0.3,
    retry_max_s=0.5,
    incomplete_grace_s=0.5,
    temperature_s=0.5,
)

__all__ = ["QUICK_TIMING", "FakeBooth", "fake_rs", "settings"]  # the backend contract's live booth uses these


class FakeClock:
    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def booth_of(serials: tuple[str, ...] = BOOTH_SERIALS) -> BoothConfig:
    return BoothConfig(rows=(serials,), reference=serials[0])


def settings(group_size: int | None = None, hardware_sync: bool = False, max_resets_per_day: int = 3,
             usb_controller_mb_s: float = 300.0) -> CaptureSettings:
    return CaptureSettings(
        frames=2,
        group_size=group_size,
        hardware_sync=hardware_sync,
        frame_timeout_s=QUICK_TIMING.frame_timeout_s,
        warmup_frames=WARMUP_FRAMES,
        max_resets_per_day=max_resets_per_day,
        profile=FAKE_PROFILE,
        usb_controller_mb_s=usb_controller_mb_s,
    )


def wait_for(condition: Callable[[], Any], what: str, deadline_s: float = DEADLINE_S) -> Any:
    """Poll ``condition`` until it returns something truthy; fail naming ``what`` after the deadline."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(0.05)
    pytest.fail(f"not within {deadline_s:g} s: {what}")


def request_of(serials: tuple[str, ...] = BOOTH_SERIALS, **changes: Any) -> StreamRequest:
    request = StreamRequest(serials, FAKE_PROFILE, WARMUP_FRAMES, False, None, 300.0, QUICK_TIMING)
    return replace(request, **changes)


@pytest.fixture
def open_server() -> Iterator[Callable[..., tuple[CameraServer, Any]]]:
    """Opens a CameraServer in this process on a fake SDK; closes every one it opened."""
    opened: list[CameraServer] = []

    def make(spec: FakeBooth, **changes: Any) -> tuple[CameraServer, Any]:
        rs = fake_rs(spec)
        server = CameraServer(rs)
        opened.append(server)
        server.open(request_of(spec.serials, **changes))
        return server, rs

    yield make
    for server in opened:
        server.close()


def streams(server: CameraServer) -> dict[str, Any]:
    return {serial: camera.stream for serial, camera in server.status().cameras.items() if camera.stream}


def problem_of(server: CameraServer, serial: str) -> Any:
    stream = streams(server).get(serial)
    return stream.problem if stream is not None else None


def all_streaming(server: CameraServer, serials: tuple[str, ...] = BOOTH_SERIALS) -> bool:
    current = streams(server)
    return all(serial in current and current[serial].state == StreamState.STREAMING and current[serial].problem is None
               for serial in serials)


def capture(server: CameraServer, serials: tuple[str, ...] = BOOTH_SERIALS, frames: int = 2) -> dict[str, Any]:
    results: dict[str, Any] = {}
    server.capture(serials, frames, lambda *event: results.__setitem__(event[1], event[2]))
    return results


def log_lines(path: Path, prefix: str) -> list[str]:
    if not path.exists():
        return []
    return [line.split()[1] for line in path.read_text().splitlines() if line.startswith(prefix)]


def live_backend(spec: FakeBooth, booth: BoothConfig | None = None, capture_settings: CaptureSettings | None = None,
                 timing: LiveTiming = QUICK_TIMING, clock: Callable[[], float] = time.monotonic) -> LiveBackend:
    return LiveBackend(booth or booth_of(spec.serials), capture_settings or settings(),
                       rs_loader=functools.partial(fake_rs, spec), timing=timing, clock=clock)


@pytest.fixture
def backends() -> Iterator[Callable[..., LiveBackend]]:
    built: list[LiveBackend] = []

    def make(spec: FakeBooth, **kwargs: Any) -> LiveBackend:
        backend = live_backend(spec, **kwargs)
        built.append(backend)
        return backend

    yield make
    for backend in built:
        backend.close()


def backend_capture(backend: LiveBackend, frames: int = 2) -> dict[str, Recording | CameraDeviceError]:
    return {r.serial: r.recording or r.error for r in backend.capture(1, frames).results}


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


def test_timeouts_bound_every_silence() -> None:
    timing = LiveTiming(frame_timeout_s=2.0, start_timeout_s=10.0, stop_timeout_s=5.0, ipc_margin_s=2.0)

    assert timing.message_timeout_s == 12.0, "a start holds the GIL: the longest silence is a start"
    assert timing.stuck_s == 6.0, "a wait twice its timeout plus margin is blocked in the SDK"


@pytest.mark.parametrize(
    ("port", "controller"),
    [
        ("/sys/devices/pci0000:00/0000:00:14.0/usb2/2-1/2-1:1.0/video4linux/video0", "0000:00:14.0"),
        ("/sys/devices/pci0000:00/0000:00:1c.4/0000:05:00.0/usb4/4-2/4-2.3/4-2.3:1.0/video4linux/video6",
         "0000:05:00.0"),  # a PCIe card behind a bridge: the card is the controller, not the bridge
        ("/sys/devices/pci0000:00/0000:00:14.0/usb3/3-1", "0000:00:14.0"),
        (r"\\?\usb#vid_8086&pid_0b07&mi_00#6&2b1a3c&0&0000#{e5323777-f976-4f5b-9b55-b94699c46e44}", ""),
        ("", ""),
    ],
)
def test_the_usb_controller_comes_from_the_physical_port(port: str, controller: str) -> None:
    assert usb_controller_of(port) == controller
    assert usb_controller_of(port, "DDS") == NETWORK


def test_a_camera_needs_its_pixels_times_two_bytes_times_fps_of_its_link() -> None:
    assert camera_link_mb_s(StreamProfile(848, 480, 848, 480, fps=15)) == pytest.approx(24.42, abs=0.01)
    assert camera_link_mb_s(StreamProfile(848, 480, 848, 480, fps=30)) == pytest.approx(48.84, abs=0.01)


def test_the_bandwidth_plan_streams_what_each_controller_carries_and_groups_the_rest() -> None:
    serials = [f"cam{index:02d}" for index in range(12)]
    at_30 = StreamProfile(848, 480, 848, 480, fps=30)
    at_15 = replace(at_30, fps=15)

    one = plan_bandwidth([(s, "0000:00:14.0") for s in serials], at_30, 300.0)
    assert one.streaming == () and [len(g.serials) for g in one.groups] == [6, 6], "6 x 48.8 MB/s fit in 300"
    assert "over budget" in one.describe()
    assert plan_bandwidth([(s, "0000:00:14.0") for s in serials], at_15, 300.0).streaming == tuple(serials)
    three = plan_bandwidth([(s, f"0000:0{i // 4}:00.0") for i, s in enumerate(serials)], at_30, 300.0)
    assert three.streaming == tuple(serials) and not three.groups
    capped = plan_bandwidth([(s, "0000:00:14.0") for s in serials], at_30, 300.0, group_size=4)
    assert [len(g.serials) for g in capped.groups] == [4, 4, 4]
    unknown = plan_bandwidth([(s, "") for s in serials], at_30, 300.0)
    assert unknown.streaming == tuple(serials), "an unknown controller never forces the fallback on a guess"
    network = plan_bandwidth([(s, NETWORK) for s in serials], at_30, 300.0)
    assert network.streaming == tuple(serials), "DDS cameras use their host's USB"
    synced = plan_bandwidth([(s, NETWORK) for s in serials[:3]], at_30, 300.0, hardware_sync=True)
    assert [synced.role_of(s) for s in serials[:3]] == [SyncRole.MASTER, SyncRole.SLAVE, SyncRole.SLAVE]


# --------------------------------------------------------------------------------------------
# Error mapping: the SDK's fault model


@pytest.mark.parametrize(
    ("message", "kind", "error_type"),
    [
        ("Frame didn't arrive within 5000", SdkFailure.TIMEOUT, FrameTimeoutError),
        ("xioctl(VIDIOC_S_FMT) failed Last Error: Device or resource busy", SdkFailure.BUSY, CameraUnavailableError),
        ("failed to set power state", SdkFailure.POWER_STATE, CameraUnavailableError),
        ("acquire: Cannot open '/dev/video0 Last Error: No such file or directory", SdkFailure.ENUMERATING,
         CameraUnavailableError),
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


def test_the_fault_model_names_the_action_to_take() -> None:
    usb2 = map_sdk_error("a", RuntimeError("Couldn't resolve requests"), "start", usb_type="2.1")
    assert isinstance(usb2, CameraConfigError)
    assert "USB 2.1 link" in usb2.message and "replug it into a USB 3 port or check the cable" in usb2.message
    settings_problem = map_sdk_error("a", RuntimeError("Couldn't resolve requests"), "start", usb_type="3.2")
    assert "booth.toml [capture]" in settings_problem.message and "USB" not in settings_problem.message
    busy = map_sdk_error("a", RuntimeError("Device or resource busy"), "start")
    assert "in use by another process" in busy.message and "never reset" in busy.message
    power = map_sdk_error("a", RuntimeError("failed to set power state"), "start")
    assert "retried once, then a hardware reset" in power.message


# --------------------------------------------------------------------------------------------
# Reset policy, replug tracking, exposure settling


def test_one_reset_per_failure_until_it_streams_again() -> None:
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
    assert tracker.appearances("a") == 1

    tracker.update({"b": True})
    assert not tracker.usable("a") and tracker.why_not("a") == "not connected"
    tracker.update({"a": False, "b": True})
    assert "re-enumerating" in tracker.why_not("a")
    clock.now += 2.0
    assert tracker.incomplete_for_s("a") == 2.0
    tracker.update({"a": True, "b": True})
    assert not tracker.usable("a") and "reappeared" in tracker.why_not("a")
    assert tracker.appearances("a") == 2, "a replug counts as a new appearance"
    clock.now += 3.0
    assert tracker.usable("a") and tracker.why_not("a") == ""

    tracker.forget("b")  # a hardware reset was issued
    tracker.update({"a": True, "b": True})
    assert not tracker.usable("b")


def test_the_tracker_is_safe_to_update_from_one_thread_while_others_read() -> None:
    tracker = DeviceTracker(settle_s=0.0)
    stop = threading.Event()
    errors: list[BaseException] = []

    def update() -> None:
        flip = False
        while not stop.is_set():
            tracker.update({f"s{i}": flip for i in range(50)})
            flip = not flip

    def read() -> None:
        try:
            while not stop.is_set():
                for i in range(50):
                    tracker.usable(f"s{i}")
                    tracker.why_not(f"s{i}")
        except BaseException as error:  # a dict changing size mid-iteration, before the lock
            errors.append(error)

    threads = [threading.Thread(target=update)] + [threading.Thread(target=read) for _ in range(2)]
    for thread in threads:
        thread.start()
    time.sleep(0.3)
    stop.set()
    for thread in threads:
        thread.join()
    assert not errors


def test_frames_count_after_the_warm_up_or_once_the_exposure_held_steady() -> None:
    blind = ExposureSettle(warmup_frames=30)
    assert [blind.add((None, None)) for _ in range(30)] == [False] * 29 + [True], "no metadata: 30 frames"

    converging = ExposureSettle(warmup_frames=30)
    exposures = [33_000.0 * 0.8**i for i in range(8)] + [5_500.0] * 10
    settled_at = next(i for i, e in enumerate(exposures, start=1) if converging.add((e, e)))
    assert 8 < settled_at <= 8 + 5, "the exposure held for 5 frames after converging"

    hunting = ExposureSettle(warmup_frames=30)
    swings = [(10_000.0 if i % 2 else 12_000.0, None) for i in range(30)]
    assert [hunting.add(e) for e in swings].index(True) == 29, "an exposure still moving waits for the warm-up"


# --------------------------------------------------------------------------------------------
# The camera process's SDK side (CameraServer), in this process


def test_every_camera_streams_and_a_capture_takes_the_frames_that_arrive_after_it(open_server: Any) -> None:
    server, _rs = open_server(FakeBooth())
    wait_for(lambda: all_streaming(server), "every camera streaming")
    before = {serial: server.latest(serial).depth_frame_number for serial in BOOTH_SERIALS}

    results = capture(server)

    for serial in BOOTH_SERIALS:
        recording = results[serial]
        assert isinstance(recording, Recording), recording
        depth, color = fake_images(serial)
        assert recording.serial == serial and recording.depth_scale == FAKE_DEPTH_SCALE
        assert len(recording.depth.images) == 2 and len(recording.color.images) == 2
        assert np.array_equal(recording.depth.images[0], depth) and np.array_equal(recording.color.images[0], color)
        assert min(recording.depth.frame_numbers) > before[serial], "frames from before the request are not taken"
        assert np.all(np.diff(recording.depth.frame_numbers) > 0)
        assert recording.depth_intrinsics.width == FAKE_SIZE[0]
        assert np.allclose(recording.color_from_depth, COLOR_FROM_DEPTH)
    counters = streams(server)
    assert all(counters[s].starts == 1 and counters[s].stops == 0 for s in BOOTH_SERIALS), "a capture starts nothing"


def test_the_preset_is_applied_before_depth_units_and_the_emitter(open_server: Any) -> None:
    profile = replace(FAKE_PROFILE, visual_preset="high_accuracy")
    server, rs = open_server(FakeBooth(serials=BOOTH_SERIALS[:1]), profile=profile)
    wait_for(lambda: all_streaming(server, BOOTH_SERIALS[:1]), "the camera streaming")

    order = [option for _, option, _ in rs.options_set]
    assert order.index("visual_preset") < order.index("depth_units") < order.index("emitter_enabled")
    assert (BOOTH_SERIALS[0], "depth_units", FAKE_DEPTH_SCALE) in rs.options_set


def test_an_unknown_preset_is_a_settings_problem_named_by_camera(open_server: Any) -> None:
    profile = replace(FAKE_PROFILE, visual_preset="no_such_preset")
    server, _ = open_server(FakeBooth(serials=BOOTH_SERIALS[:1]), profile=profile)

    problem = wait_for(lambda: problem_of(server, BOOTH_SERIALS[0]), "the preset refused")
    assert "no_such_preset" in problem.detail and "booth.toml [capture]" in problem.action


def test_previews_read_the_ring_buffer_and_never_start_or_stop_a_camera(open_server: Any) -> None:
    server, _ = open_server(FakeBooth())
    wait_for(lambda: all_streaming(server), "every camera streaming")

    frames = [server.latest(serial) for _ in range(10) for serial in BOOTH_SERIALS]

    assert all(frame is not None and frame.color_rgb is not None for frame in frames)
    assert np.array_equal(frames[0].depth_raw, fake_images(BOOTH_SERIALS[0])[0])
    counters = streams(server)
    assert {(c.starts, c.stops, c.restarts) for c in counters.values()} == {(1, 0, 0)}


def test_hardware_sync_makes_the_first_streaming_camera_master(open_server: Any) -> None:
    server, rs = open_server(FakeBooth(serials=BOOTH_SERIALS[:3]), hardware_sync=True)
    wait_for(lambda: all_streaming(server, BOOTH_SERIALS[:3]), "every camera streaming")

    sync = {serial: value for serial, option, value in rs.options_set if option == "inter_cam_sync_mode"}
    assert sync == {BOOTH_SERIALS[0]: 1.0, BOOTH_SERIALS[1]: 2.0, BOOTH_SERIALS[2]: 2.0}


def test_a_device_that_raises_while_listed_fails_alone(open_server: Any, tmp_path: Path) -> None:
    usb = tmp_path / "usb.json"
    broken, *others = BOOTH_SERIALS
    write_state(usb, listing_error=[broken])
    server, _ = open_server(FakeBooth(usb_state=str(usb)))

    wait_for(lambda: all_streaming(server, tuple(others)), "the other cameras streaming")
    status = server.status()
    assert "Cannot open '/dev/video0" in status.enumeration.unidentified[0]
    assert not status.cameras[broken].listed
    results = capture(server)
    assert isinstance(results[broken], CameraUnavailableError)
    assert all(isinstance(results[s], Recording) for s in others)

    write_state(usb, info_error=[broken])  # now its serial reads, but another field raises
    problem = wait_for(lambda: (p := problem_of(server, broken)) and p.kind == ProblemKind.ENUMERATING and p,
                       "the camera failed by serial")
    assert "Cannot open" in problem.detail
    write_state(usb)
    wait_for(lambda: all_streaming(server), "the camera streaming once it lists cleanly")


def test_framesets_missing_a_stream_are_skipped_and_counted(open_server: Any) -> None:
    gappy, depth_only, *fine = BOOTH_SERIALS
    server, _ = open_server(FakeBooth(missing_color_every=((gappy, 3), (depth_only, 1))))
    wait_for(lambda: all_streaming(server, (gappy, *fine)), "the cameras with colour streaming")
    problem = wait_for(lambda: problem_of(server, depth_only), "a camera without colour frames named")

    results = capture(server)

    assert isinstance(results[gappy], Recording) and len(results[gappy].color.images) == 2
    assert streams(server)[gappy].skipped_framesets > 0
    assert problem.kind == ProblemKind.NO_COLOR and "colour" in problem.detail
    assert isinstance(results[depth_only], CameraConfigError) and "colour" in str(results[depth_only])
    assert all(isinstance(results[s], Recording) for s in fine)


def test_a_camera_without_a_colour_sensor_is_named_as_such(open_server: Any) -> None:
    depth_only = BOOTH_SERIALS[0]
    server, _ = open_server(FakeBooth(depth_only=(depth_only,)))
    wait_for(lambda: all_streaming(server, BOOTH_SERIALS[1:]), "the other cameras streaming")

    problem = wait_for(lambda: problem_of(server, depth_only), "the depth-only camera named")
    results = capture(server)

    assert problem.kind == ProblemKind.NO_COLOR and "colour sensor" in problem.detail
    assert isinstance(results[depth_only], CameraConfigError) and "colour" in str(results[depth_only])


def test_a_temperature_that_cannot_be_read_never_costs_a_recording(open_server: Any) -> None:
    hot, cool = BOOTH_SERIALS[:2]
    server, _ = open_server(FakeBooth(serials=(hot, cool), temperature_errors=(hot,)))
    wait_for(lambda: all_streaming(server, (hot, cool)), "both cameras streaming")
    wait_for(lambda: streams(server)[cool].temperature_c == FAKE_TEMPERATURE_C, "a temperature read")

    results = capture(server, (hot, cool))

    assert isinstance(results[hot], Recording) and isinstance(results[cool], Recording)
    assert streams(server)[hot].temperature_c is None


def test_a_usb2_link_is_named_and_not_retried_until_replugged(open_server: Any, tmp_path: Path) -> None:
    usb, starts = tmp_path / "usb.json", tmp_path / "starts.log"
    slow, fine = BOOTH_SERIALS[:2]
    spec = FakeBooth(serials=(slow, fine), usb_types=((slow, "2.1"),), usb_state=str(usb), start_log=str(starts))
    server, _ = open_server(spec)
    wait_for(lambda: all_streaming(server, (fine,)), "the USB 3 camera streaming")

    problem = wait_for(lambda: problem_of(server, slow), "the USB 2 camera named")
    assert problem.kind == ProblemKind.USB2 and "USB 2.1" in problem.detail
    assert "USB 3 port or check the cable" in problem.action
    time.sleep(10 * QUICK_TIMING.poll_s)
    assert log_lines(starts, "start").count(slow) == 1, "a USB 2 link does not change until it is replugged"
    result = capture(server, (slow,))[slow]
    assert isinstance(result, CameraConfigError) and "USB 3" in str(result)

    write_state(usb, unplugged=[slow])
    wait_for(lambda: not server.status().cameras[slow].listed, "the camera unplugged")
    write_state(usb)
    wait_for(lambda: log_lines(starts, "start").count(slow) == 2, "tried again after the replug")


def test_a_busy_camera_is_in_use_by_another_process_and_never_reset(open_server: Any, tmp_path: Path) -> None:
    usb, starts = tmp_path / "usb.json", tmp_path / "starts.log"
    held, fine = BOOTH_SERIALS[:2]
    write_state(usb, busy=[held])
    server, rs = open_server(FakeBooth(serials=(held, fine), usb_state=str(usb), start_log=str(starts)))

    problem = wait_for(lambda: problem_of(server, held), "the busy camera named")
    assert problem.kind == ProblemKind.BUSY and "in use by another process" in problem.detail
    wait_for(lambda: log_lines(starts, "start").count(held) >= 3, "the busy camera retried")
    assert not server.status().cameras[held].reset_wanted and rs.resets == []

    write_state(usb)
    wait_for(lambda: all_streaming(server, (held, fine)), "streaming once the other process let go")


def test_a_power_state_failure_is_retried_once_before_a_reset_is_asked_for(open_server: Any) -> None:
    once, always, fine = BOOTH_SERIALS[:3]
    spec = FakeBooth(serials=(once, always, fine), power_state_failures=((once, 1), (always, 100)))
    server, rs = open_server(spec)

    wait_for(lambda: all_streaming(server, (once, fine)), "the camera that failed once streams on its retry")
    wait_for(lambda: server.status().cameras[always].reset_wanted, "a reset asked for after the retry failed")
    assert not server.status().cameras[once].reset_wanted
    assert rs.resets == [], "the camera process never resets on its own: the API process's policy decides"
    assert streams(server)[always].problem.kind == ProblemKind.POWER_STATE

    server.reset(always)
    wait_for(lambda: all_streaming(server, (once, always, fine)), "streaming after the reset")
    assert rs.resets == [always]


def test_a_stalled_camera_has_its_stream_restarted_and_the_others_are_left_alone(
    open_server: Any, tmp_path: Path
) -> None:
    usb = tmp_path / "usb.json"
    stall, *others = BOOTH_SERIALS
    server, _ = open_server(FakeBooth(usb_state=str(usb)))
    wait_for(lambda: all_streaming(server), "every camera streaming")

    write_state(usb, stalled=[stall])
    wait_for(lambda: streams(server)[stall].restarts >= 1, "the stalled stream restarted")
    assert streams(server)[stall].problem.kind == ProblemKind.STALLED
    result = capture(server, (stall,))[stall]
    assert isinstance(result, FrameTimeoutError) and stall in str(result)
    write_state(usb)
    wait_for(lambda: all_streaming(server), "streaming again")
    assert all(streams(server)[s].restarts == 0 and streams(server)[s].starts == 1 for s in others)


def test_a_silent_dds_camera_still_listed_is_reported_and_never_restarted(open_server: Any, tmp_path: Path) -> None:
    usb, starts = tmp_path / "usb.json", tmp_path / "starts.log"
    silent, usb_camera = BOOTH_SERIALS[:2]
    spec = FakeBooth(serials=(silent, usb_camera), dds=(silent,), usb_state=str(usb), start_log=str(starts))
    server, _ = open_server(spec)
    wait_for(lambda: all_streaming(server, (silent, usb_camera)), "both cameras streaming")
    assert server.status().plan.controllers[0].controller == NETWORK

    write_state(usb, stalled=[silent])  # its host stopped sending; librealsense still lists the device
    problem = wait_for(lambda: (p := problem_of(server, silent)) and p.kind == ProblemKind.DISCONNECTED and p,
                       "the silent DDS camera reported")
    time.sleep(3 * QUICK_TIMING.stall_s)  # long past the stall that restarts a USB camera
    assert "camera-host has sent no frame" in problem.detail
    assert log_lines(starts, "start").count(silent) == 1, "a pipeline is never started on a host that sends nothing"
    write_state(usb)
    wait_for(lambda: all_streaming(server, (silent, usb_camera)), "streaming again on the same pipeline")
    assert streams(server)[silent].restarts == 0


def test_a_wait_blocked_on_a_lost_camera_never_blocks_the_others(open_server: Any, tmp_path: Path) -> None:
    usb = tmp_path / "usb.json"
    lost, *others = BOOTH_SERIALS
    server, _ = open_server(FakeBooth(usb_state=str(usb), blocking_wait=(lost,)))
    wait_for(lambda: all_streaming(server), "every camera streaming")

    write_state(usb, unplugged=[lost])  # its wait now ignores the timeout, as on a lost DDS device
    wait_for(lambda: streams(server)[lost].sdk_call == "try_wait_for_frames" and
             streams(server)[lost].in_sdk_s > QUICK_TIMING.stuck_s, "the lost camera's reader blocked")
    results = capture(server)
    assert all(isinstance(results[s], Recording) for s in others), "the others capture on"
    assert isinstance(results[lost], CameraUnavailableError) and "disconnected" in str(results[lost])

    write_state(usb)  # back: its wait returns, as a DDS device's does
    wait_for(lambda: all_streaming(server), "streaming again")
    assert isinstance(capture(server, (lost,))[lost], Recording)
    assert all(streams(server)[s].restarts == 0 for s in others)


def test_a_reader_wedged_in_the_sdk_is_replaced_once_its_camera_is_back(open_server: Any, tmp_path: Path) -> None:
    usb = tmp_path / "usb.json"
    wedged = BOOTH_SERIALS[0]
    server, _ = open_server(FakeBooth(serials=BOOTH_SERIALS[:2], usb_state=str(usb), wedged_wait=(wedged,)))
    wait_for(lambda: all_streaming(server, BOOTH_SERIALS[:2]), "both cameras streaming")
    try:
        write_state(usb, unplugged=[wedged])
        wait_for(lambda: not server.status().cameras[wedged].listed, "the camera gone")
        write_state(usb)

        wait_for(lambda: streams(server)[wedged].replaced_readers >= 1, "a new reader for the camera that is back")
        wait_for(lambda: all_streaming(server, BOOTH_SERIALS[:2]), "streaming again on the new reader")
        assert isinstance(capture(server, (wedged,))[wedged], Recording)
    finally:
        write_state(usb, release=True)


def test_where_the_plan_does_not_fit_cameras_are_started_per_capture_in_groups(
    open_server: Any, tmp_path: Path
) -> None:
    starts = tmp_path / "starts.log"
    per_camera = camera_link_mb_s(FAKE_PROFILE)
    server, _ = open_server(FakeBooth(start_log=str(starts)), usb_controller_mb_s=2.5 * per_camera)

    plan = wait_for(lambda: server.status().plan, "a plan")
    assert plan.streaming == () and [g.serials for g in plan.groups] == [BOOTH_SERIALS[:2], BOOTH_SERIALS[2:]]
    time.sleep(5 * QUICK_TIMING.poll_s)
    assert log_lines(starts, "start") == [], "grouped cameras do not stream between captures"

    results = capture(server)

    assert all(isinstance(results[s], Recording) and len(results[s].depth.images) == 2 for s in BOOTH_SERIALS)
    assert sorted(log_lines(starts, "start")) == sorted(BOOTH_SERIALS)
    wait_for(lambda: sorted(log_lines(starts, "stop")) == sorted(BOOTH_SERIALS), "each stopped after its capture")
    assert server.latest(BOOTH_SERIALS[0]) is not None, "a preview shows the last capture's frame"
    assert sorted(log_lines(starts, "start")) == sorted(BOOTH_SERIALS), "the preview started nothing"


def test_a_deadlocked_stop_in_a_grouped_capture_keeps_its_frames(open_server: Any) -> None:
    hanger = BOOTH_SERIALS[0]
    per_camera = camera_link_mb_s(FAKE_PROFILE)
    server, _ = open_server(FakeBooth(serials=BOOTH_SERIALS[:2], hang_on_stop=(hanger,)),
                            usb_controller_mb_s=1.5 * per_camera)

    results = capture(server, BOOTH_SERIALS[:2])

    assert all(isinstance(results[s], Recording) for s in BOOTH_SERIALS[:2]), "the burst was complete before stop()"


# --------------------------------------------------------------------------------------------
# Supervision: the real spawned camera process, with the fake SDK inside


def test_live_backend_lists_maps_captures_and_reports_health(backends: Any) -> None:
    spec = FakeBooth(serials=(*BOOTH_SERIALS[1:], UNKNOWN_SERIAL))
    backend = register_backend(backends(spec, booth=booth_of()))
    backend.open()
    assert [d.serial for d in backend.list_devices()] == [*BOOTH_SERIALS[1:], UNKNOWN_SERIAL]
    mapped = backend.device_map()
    assert mapped.missing == (BOOTH_SERIALS[0],) and mapped.unknown == (UNKNOWN_SERIAL,)
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS[1:]), "ready")

    results = backend_capture(backend)

    assert isinstance(results[BOOTH_SERIALS[0]], CameraUnavailableError)
    assert all(isinstance(results[s], Recording) for s in BOOTH_SERIALS[1:])
    health = backend.health()
    assert health[BOOTH_SERIALS[1]].state == CameraState.READY
    assert health[BOOTH_SERIALS[1]].temperature_c == FAKE_TEMPERATURE_C
    assert health[BOOTH_SERIALS[1]].last_frame_time_s is not None
    assert health[BOOTH_SERIALS[0]].state == CameraState.DISCONNECTED
    assert "not in booth.toml" in health[UNKNOWN_SERIAL].detail
    backend.close()
    backend.close()
    assert not backend.supervisor.alive()


def test_previews_while_the_page_is_open_start_and_stop_no_camera(backends: Any) -> None:
    backend = backends(FakeBooth())
    backend.open()
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS), "ready")

    frames = [backend.latest_frame(serial) for _ in range(5) for serial in BOOTH_SERIALS]

    assert all(frame is not None for frame in frames)
    assert backend.latest_frame(UNKNOWN_SERIAL) is None
    assert {(s.starts, s.stops, s.restarts) for s in backend.streams().values()} == {(1, 0, 0)}


def test_a_crash_in_start_leaves_that_camera_out_and_the_others_stream(backends: Any) -> None:
    crasher = BOOTH_SERIALS[1]
    backend = backends(FakeBooth(crash_on_start=(crasher,)))
    backend.open()

    health = wait_for(lambda: (h := backend.health()[crasher]).state == CameraState.FAILED and
                      "left out" in h.detail and h, "the crashing camera left out")
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS if s != crasher),
             "the other cameras ready")
    results = backend_capture(backend)

    assert "replug" in health.detail
    assert isinstance(results[crasher], CameraProcessError) and "crashed while starting" in str(results[crasher])
    assert all(isinstance(results[s], Recording) for s in BOOTH_SERIALS if s != crasher)
    assert any(f"while starting camera {crasher}" in failure for failure in backend.supervisor.failures)


@pytest.mark.parametrize(("exitcode", "crashed"), [
    (-signal.SIGSEGV, True), (128 + signal.SIGSEGV, True), (-signal.SIGABRT, True), (-signal.SIGBUS, True),
    (-signal.SIGKILL, False), (-signal.SIGTERM, False), (1, False), (0, False), (None, False),
])
def test_only_a_fault_signal_blames_the_camera_being_started(exitcode: int | None, crashed: bool) -> None:
    # An OOM kill or an operator's SIGKILL while a camera starts is no fault of that camera.
    assert faulted(exitcode) is crashed


def test_the_camera_process_is_restarted_when_it_dies_and_its_cameras_stream_again(backends: Any) -> None:
    backend = backends(FakeBooth())
    backend.open()
    supervisor = backend.supervisor
    first = supervisor.pid
    assert first is not None
    os.kill(first, signal.SIGKILL)

    wait_for(lambda: supervisor.alive() and supervisor.pid != first, "a new camera process")
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS), "streaming again")
    assert all(isinstance(r, Recording) for r in backend_capture(backend).values())


def test_a_camera_process_that_stops_answering_is_replaced(backends: Any) -> None:
    backend = backends(FakeBooth())
    backend.open()
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS), "ready")
    hung = backend.supervisor.pid
    assert hung is not None
    os.kill(hung, signal.SIGSTOP)  # alive but silent, as when librealsense holds the GIL in a wedged call
    try:
        wait_for(lambda: any("hung" in failure for failure in backend.supervisor.failures), "the hang detected")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(hung, signal.SIGKILL)

    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS), "streaming again")
    assert backend.supervisor.pid != hung
    assert all(isinstance(r, Recording) for r in backend_capture(backend).values())


def test_the_watchdog_restarts_a_dead_camera_process() -> None:
    backend = live_backend(FakeBooth())
    try:
        backend.list_devices()
        supervisor = backend.supervisor
        assert supervisor.check()
        first = supervisor.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)
        wait_for(lambda: not supervisor.alive(), "the process gone")

        assert not supervisor.check()
        assert supervisor.alive() and supervisor.pid != first

        restarted = threading.Event()
        watchdog = Watchdog(supervisor, interval_s=0.05, on_restart=restarted.set)
        watchdog.start()
        try:
            os.kill(supervisor.pid, signal.SIGKILL)
            assert restarted.wait(timeout=DEADLINE_S), "the watchdog did not restart the process"
        finally:
            watchdog.stop()
        assert len(backend.list_devices()) == len(BOOTH_SERIALS)
    finally:
        backend.close()


def test_a_power_state_failure_gets_one_capped_reset(backends: Any, tmp_path: Path) -> None:
    resets = tmp_path / "resets.log"
    stuck, fine = BOOTH_SERIALS[:2]
    spec = FakeBooth(serials=(stuck, fine), power_state_failures=((stuck, 100),), reset_log=str(resets))
    backend = backends(spec)
    backend.open()

    wait_for(lambda: backend.health()[stuck].state == CameraState.READY, "streaming after its hardware reset")
    assert resets.read_text().split() == [stuck]
    assert backend.resets.resets_today(stuck) == 1

    capped = backends(replace(spec, reset_log=str(tmp_path / "capped.log")),
                      capture_settings=settings(max_resets_per_day=0))
    capped.open()
    health = wait_for(lambda: (h := capped.health()[stuck]).state == CameraState.FAILED and
                      "used up" in h.action and h, "the cap named")
    assert "replug" in health.action and "power state" in health.detail
    assert not (tmp_path / "capped.log").exists()


def test_unplug_and_replug_are_reported_and_a_replugged_camera_settles(backends: Any, tmp_path: Path) -> None:
    usb = tmp_path / "usb.json"
    plug = BOOTH_SERIALS[0]
    timing = replace(QUICK_TIMING, replug_settle_s=1.0, incomplete_grace_s=DEADLINE_S)
    backend = backends(FakeBooth(usb_state=str(usb)), timing=timing)
    backend.open()
    wait_for(lambda: all(backend.health()[s].state == CameraState.READY for s in BOOTH_SERIALS), "ready")

    write_state(usb, unplugged=[plug])
    wait_for(lambda: backend.health()[plug].state == CameraState.DISCONNECTED, "reported disconnected")
    result = backend_capture(backend)[plug]
    assert isinstance(result, CameraUnavailableError) and plug in str(result)
    write_state(usb, incomplete=[plug])
    wait_for(lambda: "re-enumerating" in backend.health()[plug].detail, "re-enumerating")
    write_state(usb)
    wait_for(lambda: backend.health()[plug].state == CameraState.READY, "used again once settled")
    assert isinstance(backend_capture(backend)[plug], Recording)


def test_capture_before_open_and_a_missing_sdk_are_errors() -> None:
    backend = live_backend(FakeBooth())
    with pytest.raises(CameraError, match="before open"):
        backend.capture(1, 2)
    with pytest.raises(CameraError, match="before open"):
        backend.latest_frame(BOOTH_SERIALS[0])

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


def test_exposure_metadata_settles_a_camera_before_the_warm_up_ends(open_server: Any) -> None:
    server, _ = open_server(FakeBooth(serials=BOOTH_SERIALS[:1], exposure_metadata=True), warmup_frames=300)

    wait_for(lambda: all_streaming(server, BOOTH_SERIALS[:1]), "settled on converged exposure")
    assert streams(server)[BOOTH_SERIALS[0]].settle_frames < 300
    assert streams(server)[BOOTH_SERIALS[0]].settle_frames > EXPOSURE_STEPS

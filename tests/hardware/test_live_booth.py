"""What a booth owner runs on the real booth (skipped unless asked for with ``-m hardware``).

Run on the booth PC, with every camera plugged in and the cube on its tripod in view::

    BOOTH_TOML=/etc/booth/booth.toml .venv/bin/pytest tests/hardware -m hardware -v -s

For cameras served over the network by ``booth camera-host`` processes, add ``BOOTH_DDS_DOMAIN=N``.

It checks that every camera of booth.toml enumerates (and names missing and unknown serials), that
each reports its name, firmware and a USB 3 link, prints the bandwidth plan (which cameras stream
continuously, which are captured in groups and why), that every planned camera streams with its
exposure settled, that a capture of the whole booth takes the next frames of every camera, that
previews read the newest frame without starting or stopping any camera, that a run of captures
restarts no camera, and that health reports every camera ready.

Unplug detection is interactive: set ``BOOTH_UNPLUG_SERIAL`` to one camera's serial, and the suite
asks you to unplug it (it must be reported disconnected by serial within a few seconds), then to
plug it back (it must stream again once it has re-enumerated). ``BOOTH_UNPLUG_WAIT_S`` is how
long each step waits for you (default 60 s).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cameras.booth_config import load_booth_config
from cameras.interface import BoothCamera, CameraState, capture_settings
from cameras.live import LiveBackend

pytestmark = pytest.mark.hardware

DEFAULT_BOOTH_TOML = "booth.toml"
MIN_FILL_RATE = 0.3  # a D4xx facing the booth measures well over half its pixels; less is a covered lens
USB3_PREFIX = "3"  # "3.2", "3.1": USB 2 cannot carry 848x480 depth and colour at 30 fps
POLL_INTERVAL_S = 0.5  # interactive steps poll health this often
STREAMING_WAIT_S = 60.0  # starting 12 cameras one at a time and settling their exposure
HUMAN_WAIT_S = float(os.environ.get("BOOTH_UNPLUG_WAIT_S", "60"))
SESSION_CAPTURES = 6  # captures in a row that must restart no camera
PREVIEW_ROUNDS = 10


@pytest.fixture(scope="module")
def backend() -> Iterator[LiveBackend]:
    path = Path(os.environ.get("BOOTH_TOML", DEFAULT_BOOTH_TOML))
    if not path.is_file():
        pytest.skip(f"no booth.toml at {path} (set BOOTH_TOML)")
    domain = os.environ.get("BOOTH_DDS_DOMAIN")
    live = LiveBackend(load_booth_config(path), dds_domain=int(domain) if domain else None)
    live.open()
    yield live
    live.close()


def _wait_for(backend: LiveBackend, serial: str, states: set[CameraState], budget_s: float) -> float | None:
    started = time.monotonic()
    while time.monotonic() - started < budget_s:
        if backend.health()[serial].state in states:
            return time.monotonic() - started
        time.sleep(POLL_INTERVAL_S)
    return None


def _all_ready(backend: LiveBackend) -> None:
    for serial in backend.booth.serials:
        waited = _wait_for(backend, serial, {CameraState.READY}, STREAMING_WAIT_S)
        health = backend.health()[serial]
        assert waited is not None, f"camera {serial} not ready: {health.state}: {health.detail} ({health.action})"


def test_every_booth_camera_is_connected(backend: LiveBackend) -> None:
    mapped = backend.device_map()

    assert not mapped.missing, f"booth.toml cameras not found: {mapped.describe()}"
    if mapped.unknown:
        print(f"connected cameras that booth.toml does not name: {', '.join(mapped.unknown)}")


def test_every_camera_reports_its_device_info_on_usb3(backend: LiveBackend) -> None:
    devices = {d.serial: d for d in backend.list_devices()}

    for serial in backend.booth.serials:
        device = devices[serial]
        print(f"{serial}: {device.name}, firmware {device.firmware}, USB {device.usb_type or '(network)'}")
        assert device.name and device.firmware
        on_usb3 = not device.usb_type or device.usb_type.startswith(USB3_PREFIX)  # "": served over the network
        assert on_usb3, f"camera {serial} is on USB {device.usb_type}: replug it into a USB 3 port or check the cable"


def test_the_bandwidth_plan_and_every_camera_streaming(backend: LiveBackend) -> None:
    _all_ready(backend)
    plan = backend.plan()

    assert plan is not None
    print(f"bandwidth plan: {plan.describe()}")
    print(f"streaming continuously: {', '.join(plan.streaming) or 'none'}")
    for group in plan.groups:
        print(f"captured in a group (its controller is over budget): {', '.join(group.serials)}")


def test_each_camera_captures_a_burst_on_its_own(backend: LiveBackend) -> None:
    settings = capture_settings(backend.booth)
    _all_ready(backend)
    for serial in backend.booth.serials:
        recording = BoothCamera(backend, serial).capture(1, settings.frames)
        assert recording.serial == serial and len(recording.depth.images) == settings.frames
        assert recording.depth_intrinsics.width == settings.profile.depth_width
        assert recording.color is not None and recording.color_intrinsics is not None
        fill = np.mean([np.count_nonzero(image) / image.size for image in recording.depth.images])
        assert fill >= MIN_FILL_RATE, f"camera {serial}: only {fill:.0%} of depth pixels measured"


def test_captures_and_previews_restart_no_camera(backend: LiveBackend) -> None:
    settings = capture_settings(backend.booth)
    _all_ready(backend)
    before = {serial: (s.starts, s.stops, s.restarts) for serial, s in backend.streams().items()}
    plan = backend.plan()
    assert plan is not None

    for index in range(SESSION_CAPTURES):
        started = time.monotonic()
        results = {r.serial: r for r in backend.capture(1, settings.frames).results}
        failures = {serial: str(r.error) for serial, r in results.items() if r.error is not None}
        print(f"capture {index + 1}: {time.monotonic() - started:.2f} s, {len(results) - len(failures)} cameras")
        assert not failures, failures
        for _ in range(PREVIEW_ROUNDS):
            for serial in backend.booth.serials:
                assert backend.latest_frame(serial) is not None

    after = {serial: (s.starts, s.stops, s.restarts) for serial, s in backend.streams().items()}
    for serial in plan.streaming:
        assert after[serial] == before[serial], f"camera {serial} was started, stopped or restarted: {after[serial]}"
    health = backend.health()
    for serial in backend.booth.serials:
        print(f"{serial}: {health[serial].temperature_c} degC, {health[serial].dropped_frames} frames dropped")
        assert health[serial].state == CameraState.READY, health[serial]


def test_an_unplugged_camera_is_reported_and_streams_again_after_replugging(backend: LiveBackend) -> None:
    serial = os.environ.get("BOOTH_UNPLUG_SERIAL")
    if not serial:
        pytest.skip("set BOOTH_UNPLUG_SERIAL=<serial> to walk through unplug detection")
    print(f"\nUNPLUG camera {serial} now (waiting up to {HUMAN_WAIT_S:g} s)")
    waited = _wait_for(backend, serial, {CameraState.DISCONNECTED}, HUMAN_WAIT_S)
    assert waited is not None
    result = next(iter(backend.capture(1, 1, [serial]).results))
    assert result.error is not None and serial in str(result.error)
    others = [s for s in backend.booth.serials if s != serial]
    assert all(r.recording is not None for r in backend.capture(1, 1, others).results), "the others capture on"

    print(f"PLUG camera {serial} back in (waiting up to {HUMAN_WAIT_S:g} s)")
    assert _wait_for(backend, serial, {CameraState.READY}, HUMAN_WAIT_S) is not None
    assert BoothCamera(backend, serial).capture(1, 1).serial == serial

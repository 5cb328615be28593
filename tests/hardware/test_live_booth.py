"""What a booth owner runs on the real booth (skipped unless asked for with ``-m hardware``).

Run on the booth PC, with every camera plugged in and the cube on its tripod in view::

    BOOTH_TOML=/etc/booth/booth.toml .venv/bin/pytest tests/hardware -m hardware -v

It checks that every camera of booth.toml enumerates (and names missing and unknown serials), that
each reports its name, firmware and a USB 3 link, that each captures a burst on its own and that the
whole booth captures in its configured groups, and that health reports every camera ready.

Unplug detection is interactive: set ``BOOTH_UNPLUG_SERIAL`` to one camera's serial, and the suite
asks you to unplug it (it must be reported disconnected by serial within a few seconds), then to
plug it back (it must be used again once it has re-enumerated). ``BOOTH_UNPLUG_WAIT_S`` is how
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
HUMAN_WAIT_S = float(os.environ.get("BOOTH_UNPLUG_WAIT_S", "60"))


@pytest.fixture(scope="module")
def backend() -> Iterator[LiveBackend]:
    path = Path(os.environ.get("BOOTH_TOML", DEFAULT_BOOTH_TOML))
    if not path.is_file():
        pytest.skip(f"no booth.toml at {path} (set BOOTH_TOML)")
    live = LiveBackend(load_booth_config(path))
    live.open()
    yield live
    live.close()


def test_every_booth_camera_is_connected(backend: LiveBackend) -> None:
    mapped = backend.device_map()

    assert not mapped.missing, f"booth.toml cameras not found: {mapped.describe()}"
    if mapped.unknown:
        print(f"connected cameras that booth.toml does not name: {', '.join(mapped.unknown)}")


def test_every_camera_reports_its_device_info_on_usb3(backend: LiveBackend) -> None:
    devices = {d.serial: d for d in backend.list_devices()}

    for serial in backend.booth.serials:
        device = devices[serial]
        print(f"{serial}: {device.name}, firmware {device.firmware}, USB {device.usb_type}")
        assert device.name and device.firmware
        assert device.usb_type.startswith(USB3_PREFIX), f"camera {serial} is on USB {device.usb_type}"


def test_each_camera_captures_a_burst_on_its_own(backend: LiveBackend) -> None:
    settings = capture_settings(backend.booth)
    for serial in backend.booth.serials:
        recording = BoothCamera(backend, serial).capture(1, settings.frames)
        assert recording.serial == serial and len(recording.depth.images) == settings.frames
        assert recording.depth_intrinsics.width == settings.profile.depth_width
        assert recording.color is not None and recording.color_intrinsics is not None
        fill = np.mean([np.count_nonzero(image) / image.size for image in recording.depth.images])
        assert fill >= MIN_FILL_RATE, f"camera {serial}: only {fill:.0%} of depth pixels measured"


def test_the_whole_booth_captures_in_its_groups(backend: LiveBackend) -> None:
    settings = capture_settings(backend.booth)
    started = time.monotonic()

    results = {r.serial: r for r in backend.capture(1, settings.frames).results}

    print(f"{len(results)} cameras in groups of {settings.group_size}: {time.monotonic() - started:.1f} s")
    failures = {serial: str(r.error) for serial, r in results.items() if r.error is not None}
    assert not failures, failures
    health = backend.health()
    assert all(health[serial].state == CameraState.READY for serial in backend.booth.serials), health
    for serial in backend.booth.serials:
        print(f"{serial}: {health[serial].temperature_c} degC, {health[serial].dropped_frames} frames dropped")


def _wait_for(backend: LiveBackend, serial: str, states: set[CameraState], budget_s: float) -> float | None:
    started = time.monotonic()
    while time.monotonic() - started < budget_s:
        if backend.health()[serial].state in states:
            return time.monotonic() - started
        time.sleep(POLL_INTERVAL_S)
    return None


def test_an_unplugged_camera_is_reported_and_used_again_after_replugging(backend: LiveBackend) -> None:
    serial = os.environ.get("BOOTH_UNPLUG_SERIAL")
    if not serial:
        pytest.skip("set BOOTH_UNPLUG_SERIAL=<serial> to walk through unplug detection")
    print(f"\nUNPLUG camera {serial} now (waiting up to {HUMAN_WAIT_S:g} s)")
    assert _wait_for(backend, serial, {CameraState.DISCONNECTED}, HUMAN_WAIT_S) is not None
    result = next(iter(backend.capture(1, 1, [serial]).results))
    assert result.error is not None and serial in str(result.error)

    print(f"PLUG camera {serial} back in (waiting up to {HUMAN_WAIT_S:g} s)")
    assert _wait_for(backend, serial, {CameraState.READY}, HUMAN_WAIT_S) is not None
    assert BoothCamera(backend, serial).capture(1, 1).serial == serial


def test_a_camera_unplugged_mid_burst_is_named_within_seconds(backend: LiveBackend) -> None:
    serial = os.environ.get("BOOTH_UNPLUG_SERIAL")
    if not serial:
        pytest.skip("set BOOTH_UNPLUG_SERIAL=<serial> to walk through unplug detection")
    print(f"\nUNPLUG camera {serial} while this burst runs (300 frames, about 10 s)")
    started = time.monotonic()
    result = next(iter(backend.capture(1, 300, [serial]).results))
    elapsed = time.monotonic() - started
    assert result.error is not None and serial in str(result.error), "the camera was not unplugged in time"
    print(f"reported after {elapsed:.1f} s: {result.error}")
    print(f"PLUG camera {serial} back in")
    assert _wait_for(backend, serial, {CameraState.READY}, HUMAN_WAIT_S) is not None

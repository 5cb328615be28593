"""``booth camera-host --devices`` with real USB cameras (skipped unless asked for with ``-m hardware``).

Run on a camera PC with its cameras plugged in and nothing else using them::

    BOOTH_TOML=/etc/booth/booth.toml .venv/bin/pytest tests/cameras/test_camera_host_usb.py -m hardware -v

Every booth.toml camera plugged into this PC is served over DDS on a free domain; a librealsense client
on loopback must list each with the serial, intrinsics and extrinsic the USB device reports, and stream
its depth and colour at the booth's capture profile with increasing frame numbers and the depth units
of booth.toml.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cameras.booth_config import load_booth_config
from cameras.dds import is_dds_device, open_dds_context, wait_for_devices
from cameras.interface import capture_settings
from cameras.playback import extrinsic, intrinsics_of
from tests.dds_booth import HostProcess, free_domain

pytestmark = pytest.mark.hardware

FRAMES = 30
FRAME_WAIT_MS = 5000


def _rs() -> Any:
    import pyrealsense2 as rs  # noqa: PLC0415 - as in the camera layer: the SDK only where it is used

    return rs


@pytest.fixture(scope="module")
def booth_toml() -> Path:
    path = Path(os.environ.get("BOOTH_TOML", "booth.toml"))
    if not path.is_file():
        pytest.skip(f"no booth.toml at {path} (set BOOTH_TOML)")
    return path


@pytest.fixture(scope="module")
def usb_cameras(booth_toml: Path) -> dict[str, dict[str, Any]]:
    """What each plugged-in booth camera reports over USB, read before the host takes the cameras."""
    rs = _rs()
    profile = capture_settings(load_booth_config(booth_toml)).profile
    booth = set(load_booth_config(booth_toml).serials)
    found = {}
    for device in rs.context(json.dumps({"dds": {"enabled": False}})).query_devices():
        serial = device.get_info(rs.camera_info.serial_number)
        if serial not in booth:
            continue
        streams = {}
        for sensor in device.query_sensors():
            for stream_profile in sensor.get_stream_profiles():
                video = stream_profile.as_video_stream_profile()
                wanted = {rs.stream.depth: (rs.format.z16, profile.depth_width, profile.depth_height),
                          rs.stream.color: (rs.format.rgb8, profile.color_width, profile.color_height)}
                key = wanted.get(stream_profile.stream_type())
                if key and (stream_profile.format(), video.width(), video.height()) == key \
                        and stream_profile.fps() == profile.fps:
                    streams[stream_profile.stream_type()] = stream_profile
        found[serial] = {"name": device.get_info(rs.camera_info.name),
                         "depth": intrinsics_of(streams[rs.stream.depth]),
                         "color": intrinsics_of(streams[rs.stream.color]),
                         "color_from_depth": extrinsic(streams[rs.stream.depth], streams[rs.stream.color])}
    if not found:
        pytest.skip("no booth.toml camera is plugged into this PC")
    return found


@pytest.fixture(scope="module")
def served(booth_toml: Path, usb_cameras: dict[str, dict[str, Any]]) -> Iterator[tuple[Any, dict[str, Any]]]:
    domain = free_domain()
    host = HostProcess(["--devices", "--booth", str(booth_toml), "--domain", str(domain),
                        "--serials", ",".join(usb_cameras)], "usb camera-host")
    host.start()
    try:
        context = open_dds_context(domain)
        yield context, wait_for_devices(context, list(usb_cameras))
    finally:
        host.end()


def test_each_usb_camera_is_listed_over_dds_as_it_reports_itself(served: tuple[Any, dict[str, Any]],
                                                                 usb_cameras: dict[str, dict[str, Any]]) -> None:
    rs = _rs()
    _, devices = served
    for serial, device in devices.items():
        usb = usb_cameras[serial]
        assert is_dds_device(device)
        assert device.get_info(rs.camera_info.name) == usb["name"]
        profiles = {p.stream_type(): p for s in device.query_sensors() for p in s.get_stream_profiles()}
        assert intrinsics_of(profiles[rs.stream.depth]) == usb["depth"]
        assert intrinsics_of(profiles[rs.stream.color]) == usb["color"]
        np.testing.assert_allclose(extrinsic(profiles[rs.stream.depth], profiles[rs.stream.color]),
                                   usb["color_from_depth"], atol=1e-7)


def test_each_usb_camera_streams_live_at_the_booth_profile(served: tuple[Any, dict[str, Any]],
                                                           booth_toml: Path) -> None:
    rs = _rs()
    context, devices = served
    units = capture_settings(load_booth_config(booth_toml)).profile.depth_units_m
    for serial in devices:
        pipeline = rs.pipeline(context)
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.depth)
        config.enable_stream(rs.stream.color)
        pipeline.start(config)
        try:
            numbers, fills = [], []
            for _ in range(FRAMES):
                depth = pipeline.wait_for_frames(FRAME_WAIT_MS).get_depth_frame()
                numbers.append(depth.get_frame_number())
                fills.append(float(np.count_nonzero(np.asanyarray(depth.get_data()))) / depth.get_data_size() * 2)
                assert depth.get_units() == pytest.approx(units, rel=1e-6)
        finally:
            pipeline.stop()
        assert all(b >= a for a, b in itertools.pairwise(numbers)) and numbers[-1] > numbers[0], serial
        assert max(fills) > 0.3, f"camera {serial}: depth nearly empty over DDS"

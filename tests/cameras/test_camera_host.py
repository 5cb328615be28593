"""``booth camera-host --playback`` against the real SDK: a librealsense DDS client on loopback.

The booth is the contract's (one row of four cameras at 424x240, one height, two captures of two
frames); one host serves it for most tests, on a DDS domain no other process of this machine uses.
"""

from __future__ import annotations

import itertools
import shutil
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cameras.bag_writer import write_bag
from cameras.camera_host_devices import DeviceHost
from cameras.camera_host_server import pyrealdds
from cameras.dds import (
    DdsError,
    check_domain,
    dds_context_settings,
    is_dds_device,
    open_dds_context,
    wait_for_devices,
)
from cameras.interface import StreamProfile
from cameras.playback import extrinsic, intrinsics_of, read_recording
from cameras.recording import Recording
from cameras.recording_set import open_recording_set
from cameras.synth import synthesize
from service.cli import main
from tests.dds_booth import HostError, HostProcess, camera_hosts, domain_in_use, free_domain

SEED = 5
FPS = 15
FRAME_WAIT_MS = 5000
GONE_TIMEOUT_S = 60.0  # a deadline, not a speed: a disconnected device goes at once, a vanished one after ~3 s


def _rs() -> Any:
    import pyrealsense2 as rs  # noqa: PLC0415 - as in the camera layer: the SDK only where it is used

    return rs


@pytest.fixture(scope="module")
def booth_set(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> Path:
    """The contract booth, with the last camera's recording of the second position removed."""
    root = tmp_path_factory.mktemp("dds") / "booth"
    synthesize(root, scenario=str(scenario), seed=SEED, workers=2)
    recordings = open_recording_set(root)
    second = list(recordings.positions)[1]
    recordings.positions[second][recordings.booth.serials[-1]].unlink()
    return root


@pytest.fixture(scope="module")
def recordings(booth_set: Path) -> dict[str, dict[str, Recording]]:
    """Every recording of the set as the project's reader reads it: ``{position: {serial: Recording}}``."""
    listing = open_recording_set(booth_set)
    return {position: {serial: read_recording(path) for serial, path in files.items()}
            for position, files in listing.positions.items()}


@pytest.fixture(scope="module")
def domain() -> int:
    return free_domain()


@pytest.fixture(scope="module")
def client(domain: int) -> Iterator[Any]:
    context = open_dds_context(domain, "booth-tests")
    yield context
    del context


@pytest.fixture(scope="module")
def hosts(booth_set: Path, domain: int) -> Iterator[Any]:
    serials = open_recording_set(booth_set).booth.serials
    with camera_hosts(booth_set, [serials], domain, fps=FPS) as running:
        yield running


@pytest.fixture(scope="module")
def devices(hosts: Any, client: Any, booth_set: Path) -> dict[str, Any]:
    return wait_for_devices(client, open_recording_set(booth_set).booth.serials)


def _positions(recordings: dict[str, dict[str, Recording]]) -> list[str]:
    return sorted(recordings)


def _profiles(device: Any) -> dict[str, Any]:
    rs = _rs()
    found = {}
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            found[profile.stream_name()] = profile
    assert found, "the device offers no stream"
    return {name: profile for name, profile in found.items() if profile.stream_type() in (rs.stream.depth,
                                                                                            rs.stream.color)}


class Stream:
    """``rs.pipeline`` on one served camera (depth, and colour when it has it)."""

    def __init__(self, client: Any, serial: str, color: bool = True) -> None:
        rs = _rs()
        self.pipeline = rs.pipeline(client)
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.depth)
        if color:
            config.enable_stream(rs.stream.color)
        self.profile = self.pipeline.start(config)

    def frames(self, count: int) -> list[tuple[np.ndarray, np.ndarray | None, int, float, Any]]:
        """(depth, colour, depth frame number, depth timestamp ms, timestamp domain) of ``count`` framesets."""
        out = []
        for _ in range(count):
            frames = self.pipeline.wait_for_frames(FRAME_WAIT_MS)
            depth, color = frames.get_depth_frame(), frames.get_color_frame()
            out.append((np.asanyarray(depth.get_data()).copy(),
                        np.asanyarray(color.get_data()).copy() if color else None,
                        depth.get_frame_number(), depth.get_timestamp(), depth.get_frame_timestamp_domain()))
        return out

    def close(self) -> None:
        self.pipeline.stop()


def _index_of(image: np.ndarray, candidates: list[np.ndarray]) -> int | None:
    return next((i for i, candidate in enumerate(candidates) if np.array_equal(image, candidate)), None)


def test_domain_rule_and_client_settings() -> None:
    assert check_domain("17") == 17
    for bad in (-1, 233, "x", 1.5, True):
        with pytest.raises(DdsError, match="DDS domain"):
            check_domain(bad)
    settings = dds_context_settings(42, "me")["dds"]
    assert (settings["enabled"], settings["domain"], settings["participant"]) == (True, 42, "me")
    assert settings["device"]["control"]["reply-timeout-ms"] >= 10_000


def test_the_listing_carries_each_camera_as_recorded(devices: dict[str, Any], recordings: dict, domain: int) -> None:
    rs = _rs()
    assert domain_in_use(domain)  # the helper's own check sees the host's participant
    first = recordings[_positions(recordings)[0]]
    for serial, device in devices.items():
        recording = first[serial]
        assert is_dds_device(device)
        assert device.get_info(rs.camera_info.name) == recording.device.name
        assert device.get_info(rs.camera_info.firmware_version) == recording.device.firmware
        assert device.get_info(rs.camera_info.product_line) == "D400"
        profiles = _profiles(device)
        depth, color = profiles["Depth"], profiles["Color"]
        assert (depth.format(), color.format()) == (rs.format.z16, rs.format.rgb8)
        assert depth.fps() == FPS
        assert intrinsics_of(depth) == recording.depth_intrinsics
        assert intrinsics_of(color) == recording.color_intrinsics
        np.testing.assert_allclose(extrinsic(depth, color), recording.color_from_depth, atol=1e-7)
        np.testing.assert_allclose(extrinsic(color, depth), np.linalg.inv(recording.color_from_depth), atol=1e-6)
        assert device.first_depth_sensor().get_depth_scale() == pytest.approx(recording.depth_scale, rel=1e-7)


def test_a_pipeline_gets_the_exact_pixels_of_the_position_live(devices: dict[str, Any], client: Any,
                                                               recordings: dict, hosts: Any) -> None:
    rs = _rs()
    first = _positions(recordings)[0]
    hosts.switch(first)
    serial = next(iter(devices))
    recording = recordings[first][serial]
    stream = Stream(client, serial)
    try:
        frames = stream.frames(12)
    finally:
        stream.close()
    depth_images = list(recording.depth.images)
    for depth, color, _, _, domain in frames:
        index = _index_of(depth, depth_images)
        assert index is not None, "a depth image that is not one of the position's recorded frames"
        paired = recording.frames()[index].color_rgb
        assert color is not None and np.array_equal(color, paired)
        assert domain == rs.timestamp_domain.system_time
    assert {_index_of(depth, depth_images) for depth, *_ in frames} == set(range(len(depth_images)))
    numbers = [number for _, _, number, _, _ in frames]
    stamps = [stamp for _, _, _, stamp, _ in frames]
    assert all(b > a for a, b in itertools.pairwise(numbers))
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert abs(stamps[-1] - time.time() * 1000) < 60_000  # this host's clock, not the recording's


def test_switching_serves_the_named_position_and_nothing_older(devices: dict[str, Any], client: Any,
                                                              recordings: dict, hosts: Any) -> None:
    first, second = _positions(recordings)[:2]
    serial = next(iter(devices))
    old = list(recordings[first][serial].depth.images)
    new = list(recordings[second][serial].depth.images)
    assert all(_index_of(image, old) is None for image in new)
    hosts.switch(first)
    stream = Stream(client, serial)
    try:
        stream.frames(3)
        hosts.switch(second)
        after = [depth for depth, *_ in stream.frames(12)]
    finally:
        stream.close()
    kinds = ["new" if _index_of(d, new) is not None else "old" if _index_of(d, old) is not None else "?"
             for d in after]
    assert "?" not in kinds
    assert kinds[-1] == "new" and "old" not in kinds[kinds.index("new"):]
    # at most what was in flight when the host said it serves the new position precedes it
    assert kinds.index("new") <= 3


def test_a_camera_without_a_recording_there_sends_nothing_and_says_so(devices: dict[str, Any], client: Any,
                                                                      recordings: dict, hosts: Any) -> None:
    second = _positions(recordings)[1]
    silent = next(serial for serial in devices if serial not in recordings[second])
    hosts.switch(second)
    assert f"camera {silent} sends no frames at {second}" in hosts.hosts[0].stderr()
    stream = Stream(client, silent)
    try:
        assert not stream.pipeline.try_wait_for_frames(1500)[0]
    finally:
        stream.close()


def test_an_unknown_position_is_refused_and_the_host_serves_on(hosts: Any, recordings: dict) -> None:
    with pytest.raises(HostError, match="unknown position 'h99-c9'"):
        hosts.switch("h99-c9")
    hosts.switch(_positions(recordings)[0])


@pytest.fixture
def depth_only_set(tmp_path: Path, booth_set: Path) -> Path:
    """A one-camera copy of the booth whose recordings have no colour stream."""
    source = open_recording_set(booth_set)
    serial = source.booth.serials[0]
    root = tmp_path / "depth-only"
    root.mkdir()
    shutil.copy(booth_set / "booth.toml", root / "booth.toml")
    for position, files in source.positions.items():
        (root / position).mkdir()
        recording = read_recording(files[serial])
        write_bag(root / position / f"{serial}.bag", Recording(recording.device, recording.depth_scale,
                                                             recording.depth_intrinsics, recording.depth, None, None))
    return root


def test_a_recording_without_colour_is_served_depth_only(depth_only_set: Path) -> None:
    rs = _rs()
    serial = open_recording_set(depth_only_set).booth.serials[0]
    position = sorted(p.name for p in depth_only_set.iterdir() if p.is_dir())[0]
    expected = read_recording(depth_only_set / position / f"{serial}.bag")
    own = free_domain()
    context = open_dds_context(own)
    with camera_hosts(depth_only_set, [[serial]], own, fps=FPS):
        device = wait_for_devices(context, [serial])[serial]
        assert set(_profiles(device)) == {"Depth"}
        assert [s.get_info(rs.camera_info.name) for s in device.query_sensors()] == ["Stereo Module"]
        stream = Stream(context, serial, color=False)
        try:
            frames = stream.frames(4)
        finally:
            stream.close()
    assert all(_index_of(depth, list(expected.depth.images)) is not None for depth, *_ in frames)
    assert all(color is None for _, color, *_ in frames)


def test_sigterm_disconnects_the_cameras_and_ends_cleanly(booth_set: Path) -> None:
    serial = open_recording_set(booth_set).booth.serials[1]
    own = free_domain()
    context = open_dds_context(own)
    with camera_hosts(booth_set, [[serial]], own, fps=FPS) as running:
        wait_for_devices(context, [serial])
        host = running.hosts[0]
        host.signal(signal.SIGTERM)
        assert host.wait() == 0, host.stderr()
    rs = _rs()
    deadline = time.monotonic() + GONE_TIMEOUT_S
    while any(d.get_info(rs.camera_info.serial_number) == serial for d in context.query_devices()):
        assert time.monotonic() < deadline, f"camera {serial} still listed after its host ended"
        time.sleep(0.1)
    assert "Traceback" not in host.stderr()


def _fails(capsys: pytest.CaptureFixture[str], *arguments: str) -> str:
    assert main(["camera-host", *arguments]) == 1
    return capsys.readouterr().err


def test_bad_input_is_a_clear_error_naming_it(tmp_path: Path, booth_set: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert "camera 999999999999 is not in booth.toml" in _fails(
        capsys, "--playback", str(booth_set), "--serials", "999999999999")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert str(empty) in _fails(capsys, "--playback", str(empty))
    assert "--domain: 300 is outside [0, 232]" in _fails(capsys, "--playback", str(booth_set), "--domain", "300")
    assert "--fps: 0" in _fails(capsys, "--playback", str(booth_set), "--fps", "0")
    broken = tmp_path / "broken"
    shutil.copytree(booth_set, broken)
    first = sorted(p for p in broken.iterdir() if p.is_dir())[0]
    damaged = first / f"{open_recording_set(broken).booth.serials[0]}.bag"
    damaged.write_bytes(b"not a rosbag" * 100)
    assert str(damaged) in _fails(capsys, "--playback", str(broken), "--domain", str(free_domain()))


@pytest.fixture(scope="module")
def relay_booth(tmp_path_factory: pytest.TempPathFactory, booth_set: Path, recordings: dict) -> Path:
    """A booth.toml whose capture profile is the recordings' (424x240 at FPS)."""
    sample = next(iter(next(iter(recordings.values())).values()))
    depth, color = sample.depth_intrinsics, sample.color_intrinsics
    path = tmp_path_factory.mktemp("relay") / "booth.toml"
    path.write_text((booth_set / "booth.toml").read_text(encoding="utf-8") + (
        f"\n[capture]\ndepth_width = {depth.width}\ndepth_height = {depth.height}\n"
        f"color_width = {color.width}\ncolor_height = {color.height}\nfps = {FPS}\n"), encoding="utf-8")
    return path


def test_a_relay_serves_another_domains_cameras_exactly(hosts: Any, domain: int, devices: dict[str, Any],
                                                       relay_booth: Path, recordings: dict) -> None:
    rs = _rs()
    serials = list(devices)[:2]
    first = _positions(recordings)[0]
    hosts.switch(first)
    served = free_domain()
    context = open_dds_context(served)
    relay = HostProcess(["--devices", "--source-dds-domain", str(domain), "--domain", str(served), "--booth",
                         str(relay_booth), "--serials", ",".join(serials)], "relay")
    try:
        relay.start()
        relayed = wait_for_devices(context, serials)
        for serial, device in relayed.items():
            recording = recordings[first][serial]
            assert is_dds_device(device)
            assert device.get_info(rs.camera_info.name) == recording.device.name
            assert device.get_info(rs.camera_info.firmware_version) == recording.device.firmware
            profiles = _profiles(device)
            assert intrinsics_of(profiles["Depth"]) == recording.depth_intrinsics
            assert intrinsics_of(profiles["Color"]) == recording.color_intrinsics
            np.testing.assert_allclose(extrinsic(profiles["Depth"], profiles["Color"]), recording.color_from_depth,
                                       atol=1e-7)
            assert device.first_depth_sensor().get_depth_scale() == pytest.approx(recording.depth_scale, rel=1e-7)
        serial = serials[0]
        recording = recordings[first][serial]
        stream = Stream(context, serial)
        try:
            frames = stream.frames(6)
            counter = stream.pipeline.wait_for_frames(FRAME_WAIT_MS).get_depth_frame()
            assert counter.get_frame_metadata(rs.frame_metadata_value.frame_counter) == counter.get_frame_number()
        finally:
            stream.close()
        for depth, color, _, _, timestamp_domain in frames:
            index = _index_of(depth, list(recording.depth.images))
            assert index is not None
            assert np.array_equal(color, recording.frames()[index].color_rgb)
            assert timestamp_domain == rs.timestamp_domain.system_time  # the upstream host's clock, passed on
        numbers = [number for _, _, number, _, _ in frames]
        assert all(b > a for a, b in itertools.pairwise(numbers))

        # a relay asked for a profile the cameras lack names them and what they offer
        wrong = HostProcess(["--devices", "--source-dds-domain", str(domain), "--domain", str(free_domain()),
                             "--serials", serial], "wrong-profile relay")
        with pytest.raises(HostError, match=rf"camera {serial}: has no depth z16 848x480@30 \(it offers "
                                            rf"{recording.depth_intrinsics.width}x"):
            wrong.start()
        wrong.end()

        # the upstream host goes: the relay drops its cameras; it comes back: they are served again
        hosts.kill(0, signal.SIGTERM)
        _wait_listed(context, serials, listed=False)
        hosts.restart(0)
        _wait_listed(context, serials, listed=True)
        stream = Stream(context, serial)
        try:
            assert _index_of(stream.frames(2)[-1][0], list(recording.depth.images)) is not None
        finally:
            stream.close()
        assert f"camera {serial} left DDS domain {domain}" in relay.stderr()
    finally:
        relay.end()


def _wait_listed(context: Any, serials: list[str], listed: bool) -> None:
    rs = _rs()
    deadline = time.monotonic() + GONE_TIMEOUT_S + 15.0  # a restart reads its recordings before it broadcasts
    while True:
        present = {d.get_info(rs.camera_info.serial_number) for d in context.query_devices()}
        if all((serial in present) == listed for serial in serials):
            return
        assert time.monotonic() < deadline, f"cameras {serials} {'never listed' if listed else 'still listed'}"
        time.sleep(0.2)


def test_a_device_host_names_the_cameras_it_cannot_find(capsys: pytest.CaptureFixture[str]) -> None:
    participant = pyrealdds().participant()
    served = free_domain()
    participant.init(served, "booth-tests")
    warnings: list[str] = []
    host = DeviceHost(["123456789012"], participant, StreamProfile(), free_domain(), warnings.append)
    with pytest.raises(DdsError, match="cameras 123456789012: not found on DDS domain"):
        host.wait_for_cameras(timeout_s=1.0)
    host.close()
    assert "serve itself" in _fails(capsys, "--devices", "--source-dds-domain", "150", "--domain", "150")
    assert "go with --devices" in _fails(capsys, "--playback", "x", "--source-dds-domain", "150")


@pytest.mark.parametrize("fast", [True, False])
def test_an_image_message_holds_exactly_the_pixels_given(fast: bool, rng: np.random.Generator) -> None:
    from cameras.camera_host_server import _ImageBuffer  # noqa: PLC0415 - the one private piece worth its own test

    dds = pyrealdds()
    for shape, dtype in (((240, 424), np.uint16), ((240, 424, 3), np.uint8)):
        buffer = _ImageBuffer(dds, shape[1], shape[0], 1 if len(shape) == 2 else 3, np.dtype(dtype))
        assert buffer.fast  # pyrealdds 2.59 exposes the message's own buffer
        if not fast:
            buffer._address = None
        for _ in range(2):  # the second fill must replace the first
            image = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype)
            message = buffer.fill(image, dds.time.from_ns(123))
            assert np.array_equal(np.frombuffer(message.data, dtype).reshape(shape), image)
        with pytest.raises(DdsError, match="where the stream serves"):
            buffer.fill(image[:10], dds.time.from_ns(1))

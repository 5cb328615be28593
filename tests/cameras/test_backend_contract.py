"""One contract for every camera backend: virtual booth, playback of a recording set, and the live
backend (its real spawned camera process, with pyrealsense2 faked at its boundary).

The booth is a single row of four cameras at 424 x 240 to keep every backend fast.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from calibration.transforms import check_transform
from cameras.errors import CameraDeviceError, CameraError, CameraUnavailableError, FrameTimeoutError
from cameras.interface import (
    BoothCamera,
    Camera,
    CameraBackend,
    CameraResult,
    CameraState,
    Fault,
    FaultKind,
    StreamProfile,
    register_backend,
)
from cameras.live import LiveBackend
from cameras.playback_backend import PlaybackBackend
from cameras.synth import booth_config_for, synthesize
from cameras.virtual_backend import VirtualBackend
from cameras.virtual_booth import build_booth, load_scenario
from tests.cameras.test_live_backend import QUICK_TIMING, FakeBooth, fake_rs, settings

TINY_SCENARIO = """\
# One row of four cameras, one cube height with two captures, two frames: the contract's booth.
base = "quick"
name = "contract"
rows = 1
row_heights_m = [1.15]
frames_per_position = 2
[cube]
heights_m = [0.80]                       # below the row: every camera sees three faces
captures_per_height = 2
"""
SEED = 11
PROFILE = StreamProfile(424, 240, 424, 240, fps=30, depth_units_m=0.001)
FRAMES = 2
BACKENDS = ("virtual", "playback", "live")
UNKNOWN = "000000000000"

BackendFactory = Callable[..., CameraBackend]


def write_scenario(folder: Path, text: str = TINY_SCENARIO) -> Path:
    """The contract booth's scenario file in ``folder``."""
    path = folder / "contract.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def recording_set(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> Path:
    out = tmp_path_factory.mktemp("sets") / "contract"
    synthesize(out, scenario=str(scenario), seed=SEED, workers=2)
    return out


def playback(request: pytest.FixtureRequest, faults: Sequence[Fault]) -> PlaybackBackend:
    root = request.getfixturevalue("recording_set")
    return PlaybackBackend(root, faults=faults, pool=request.getfixturevalue("read_pool"))


@pytest.fixture(params=BACKENDS)
def make_backend(request: pytest.FixtureRequest, scenario: Path) -> Iterator[BackendFactory]:
    """Builds the parametrised backend with optional faults; closes whatever it built."""
    built: list[CameraBackend] = []

    def make(faults: Sequence[Fault] = ()) -> CameraBackend:
        kind = request.param
        if kind == "virtual":
            backend: CameraBackend = VirtualBackend(scenario, seed=SEED, faults=faults)
        elif kind == "playback":
            backend = playback(request, faults)
        else:
            booth = booth_config_for(build_booth(load_scenario(scenario), SEED))
            spec = FakeBooth(serials=booth.serials, faults=tuple(faults))
            backend = LiveBackend(booth, settings(group_size=2), functools.partial(fake_rs, spec), timing=QUICK_TIMING)
        built.append(backend)
        return backend

    yield make
    for backend in built:
        backend.close()


@pytest.fixture
def backend(make_backend: BackendFactory) -> CameraBackend:
    return make_backend()


def burst(
    backend: CameraBackend, serials: Sequence[str] | None = None, frames: int = FRAMES
) -> dict[str, CameraResult]:
    results: dict[str, CameraResult] = {}
    for result in backend.capture(1, frames, serials).results:
        assert result.serial not in results, f"camera {result.serial} answered twice"
        results[result.serial] = result
    return results


def test_backend_meets_the_protocol(backend: CameraBackend) -> None:
    assert register_backend(backend) is backend
    assert isinstance(backend, CameraBackend)
    assert backend.name in BACKENDS
    with pytest.raises(TypeError, match="lacks"):
        register_backend(object())


def test_lists_every_booth_camera_with_its_device_info(backend: CameraBackend) -> None:
    devices = backend.list_devices()

    assert [d.serial for d in devices] == list(backend.booth.serials)
    assert all(d.name and d.firmware and d.usb_type for d in devices)


def test_a_burst_is_k_frames_per_camera_with_both_calibrations(backend: CameraBackend) -> None:
    backend.open(PROFILE)

    results = burst(backend)

    assert set(results) == set(backend.booth.serials)
    for serial, result in results.items():
        assert result.error is None, result.error
        recording = result.recording
        assert recording is not None and recording.serial == serial and recording.device.serial == serial
        assert len(recording.depth.images) == FRAMES and recording.depth_scale > 0
        intrinsics, color_intrinsics = recording.depth_intrinsics, recording.color_intrinsics
        assert color_intrinsics is not None and recording.color is not None
        for image in recording.depth.images:
            assert image.dtype == np.uint16 and image.shape == (intrinsics.height, intrinsics.width)
        for image in recording.color.images:
            assert image.dtype == np.uint8 and image.shape == (color_intrinsics.height, color_intrinsics.width, 3)
        check_transform(recording.color_from_depth)
        assert np.all(np.diff(recording.depth.timestamps_ms) > 0)
        assert np.all(np.diff(recording.depth.frame_numbers) > 0)


def test_a_subset_of_cameras_and_an_unknown_serial(backend: CameraBackend) -> None:
    backend.open(PROFILE)
    first = backend.booth.serials[0]

    results = burst(backend, [first, UNKNOWN], frames=1)

    assert set(results) == {first, UNKNOWN}
    assert results[first].recording is not None and len(results[first].recording.depth.images) == 1
    error = results[UNKNOWN].error
    assert isinstance(error, CameraUnavailableError) and UNKNOWN in str(error)


def test_health_follows_open_capture_and_close(backend: CameraBackend) -> None:
    serial = backend.booth.serials[0]
    assert backend.health()[serial].state == CameraState.CLOSED
    backend.open(PROFILE)

    burst(backend, [serial], frames=1)

    health = backend.health()[serial]
    assert health.state == CameraState.READY and health.connected
    assert health.last_frame_time_s is not None and health.dropped_frames >= 0
    camera = BoothCamera(backend, serial)
    assert isinstance(camera, Camera) and camera.health() == health


def test_close_is_idempotent_and_capture_needs_open(backend: CameraBackend) -> None:
    with pytest.raises(CameraError, match="before open"):
        backend.capture(1, FRAMES)
    backend.open(PROFILE)
    with pytest.raises(CameraError, match="at least one frame"):
        backend.capture(1, 0)

    backend.close()
    backend.close()

    with pytest.raises(CameraError):
        backend.capture(1, FRAMES)


@pytest.mark.parametrize(
    ("kind", "error_type"),
    [
        (FaultKind.VANISH, CameraUnavailableError),
        (FaultKind.TIMEOUT, FrameTimeoutError),
        (FaultKind.MISSING, CameraUnavailableError),
    ],
)
def test_a_faulty_camera_is_named_and_spares_the_others(
    make_backend: BackendFactory, kind: FaultKind, error_type: type[CameraDeviceError]
) -> None:
    backend = make_backend([Fault("213622070102", kind, after_frames=1)])
    faulty = "213622070102"
    backend.open(PROFILE)

    results = burst(backend)

    error = results[faulty].error
    assert isinstance(error, error_type) and faulty in str(error)
    assert all(results[s].recording is not None for s in backend.booth.serials if s != faulty)
    listed = [d.serial for d in backend.list_devices()]
    assert (faulty in listed) == (kind == FaultKind.TIMEOUT), "a vanished or missing camera is not listed"
    assert backend.health()[faulty].state in (CameraState.DISCONNECTED, CameraState.FAILED)


# --------------------------------------------------------------------------------------------
# The simulators: which capture a height serves, and a replug


@pytest.fixture(params=["virtual", "playback"])
def simulator(request: pytest.FixtureRequest, scenario: Path) -> Iterator[BackendFactory]:
    built: list[CameraBackend] = []

    def make(faults: Sequence[Fault] = ()) -> CameraBackend:
        if request.param == "virtual":
            backend: CameraBackend = VirtualBackend(scenario, seed=SEED, faults=faults)
        else:
            backend = playback(request, faults)
        built.append(backend)
        return backend

    yield make
    for backend in built:
        backend.close()


def test_each_capture_of_a_height_serves_the_next_unused_one(simulator: BackendFactory) -> None:
    backend = simulator()
    backend.open()
    serial = backend.booth.serials[0]

    sources = [backend.capture(1, 1, [serial]).source for _ in range(2)]

    assert sources == ["h01-c1", "h01-c2"]
    with pytest.raises(CameraError, match="all 2 captures of height 1 are used"):
        backend.capture(1, 1)
    with pytest.raises(CameraError, match="no captures of height 7"):
        backend.capture(7, 1)


def test_a_vanished_camera_is_gone_until_replugged(simulator: BackendFactory) -> None:
    vanishing = "213622070103"
    backend = simulator([Fault(vanishing, FaultKind.VANISH, at_capture=1, until_capture=2, after_frames=1)])
    backend.open()

    first = burst(backend, [vanishing], frames=1)
    assert "disconnected after 1 of 1 frames" in str(first[vanishing].error)
    assert vanishing not in [d.serial for d in backend.list_devices()]
    assert backend.health()[vanishing].state == CameraState.DISCONNECTED

    second = burst(backend, [vanishing], frames=1)
    assert second[vanishing].recording is not None, "back after the replug"
    assert backend.health()[vanishing].state == CameraState.READY


def test_a_profile_the_recordings_do_not_match_is_refused(simulator: BackendFactory) -> None:
    backend = simulator()
    wide = StreamProfile(1280, 720, 1280, 720)
    try:
        backend.open(wide)
    except CameraError as error:
        assert "1280" in str(error)  # the virtual booth knows its resolution up front
        return
    result = burst(backend, frames=1)[backend.booth.serials[0]]
    assert result.error is not None and "the profile asks for 1280x720" in str(result.error)


def test_the_backends_and_the_capture_manager_import_without_the_sdk() -> None:
    modules = "cameras.interface, cameras.capture, cameras.playback_backend, cameras.virtual_backend, cameras.live"
    code = f"import sys, {modules}; print('pyrealsense2' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False", "playback reads in workers; the live SDK loads in the camera process"

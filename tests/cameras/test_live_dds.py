"""The live backend against the real SDK: ``booth camera-host`` processes serve a small virtual booth
over DDS on loopback, and the live backend finds, streams and captures them as it would USB cameras.

Twelve cameras (a 3 x 4 booth at 424 x 240) come from four hosts of three cameras each, on a DDS
domain no other process of this machine uses. The tests run in order on one booth of hosts: a
12-camera capture (every frame bit for bit one the hosts serve), previews from the ring buffer,
``kill -9`` of one host (its cameras reported disconnected, the others capture on), its restart
(streaming and capturing again, nobody else restarted), and a host serving depth only (the missing
colour named). Waits poll for the outcome with a generous deadline; nothing asserts elapsed time.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cameras.bag_writer import write_bag
from cameras.booth_config import BoothConfig, load_booth_config
from cameras.errors import CameraConfigError, CameraUnavailableError
from cameras.interface import CameraState, CaptureSettings, StreamProfile
from cameras.live import LiveBackend, LiveTiming
from cameras.playback import read_recording
from cameras.recording import Recording
from cameras.recording_set import open_recording_set
from cameras.synth import synthesize
from tests.dds_booth import CameraHosts, camera_hosts, free_domain

SEED = 3
FPS = 10  # four hosts and the client on a shared 2-core machine
SIZE = (424, 240)
FRAMES = 2
POSITION = "h01-c1"  # what the hosts serve first (the first position in sorted order)
DEADLINE_S = 60.0  # every wait for an outcome: discovery, starts and settling on a loaded machine
LISTED_S = 30.0  # the depth-only host's camera named; beyond this its host is started once more
SCENARIO = """\
base = "quick"
name = "dds-booth"
frames_per_position = 2
[cube]
heights_m = [1.10]
captures_per_height = 1
"""
TIMING = LiveTiming(frame_timeout_s=2.0, incomplete_grace_s=3.0)


def wait_for(condition: Callable[[], Any], what: str | Callable[[], str], deadline_s: float = DEADLINE_S) -> Any:
    """``condition()``'s first true value within ``deadline_s``; fails saying ``what`` (or what it returns then)."""
    value = wait_for_or_none(condition, deadline_s)
    if value is None:
        pytest.fail(f"not within {deadline_s:g} s: {what() if callable(what) else what}")
    return value


def wait_for_or_none(condition: Callable[[], Any], deadline_s: float) -> Any:
    """``condition()``'s first true value within ``deadline_s``, else None."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(0.2)
    return None


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Linux /proc), deepest last."""
    found: list[int] = []
    pending = [pid]
    while pending:
        parent = pending.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            found += children
            pending += children
    return found


def kill_hard(hosts: CameraHosts, index: int) -> None:
    """``kill -9`` host ``index``, then end what it had started (its reader processes, orphaned by a
    SIGKILL), by process id: the test leaves nothing behind."""
    process = hosts.hosts[index].process
    assert process is not None
    orphans = descendants(process.pid)
    hosts.kill(index, signal.SIGKILL)
    for pid in orphans:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def booth_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("live-dds")
    scenario = folder / "scenario.toml"
    scenario.write_text(SCENARIO, encoding="utf-8")
    synthesize(folder / "booth", scenario=str(scenario), seed=SEED, workers=2)
    return folder / "booth"


@pytest.fixture(scope="module")
def booth(booth_set: Path) -> BoothConfig:
    return load_booth_config(booth_set / "booth.toml")


@pytest.fixture(scope="module")
def served(booth_set: Path) -> dict[str, Recording]:
    """What the hosts serve, as the project's reader reads it: each camera's recording of POSITION."""
    files = open_recording_set(booth_set).positions[POSITION]
    return {serial: read_recording(path) for serial, path in files.items()}


@pytest.fixture(scope="module")
def domain() -> int:
    return free_domain()


@pytest.fixture(scope="module")
def hosts(booth_set: Path, booth: BoothConfig, domain: int) -> Iterator[CameraHosts]:
    groups = [list(booth.serials[start:start + 3]) for start in range(0, 12, 3)]
    with camera_hosts(booth_set, groups, domain, fps=FPS) as running:
        yield running


@pytest.fixture(scope="module")
def backend(hosts: CameraHosts, booth: BoothConfig, domain: int) -> Iterator[LiveBackend]:
    settings = CaptureSettings(frames=FRAMES, warmup_frames=5, profile=StreamProfile(*SIZE, *SIZE, fps=FPS))
    live = LiveBackend(booth, settings, timing=TIMING, dds_domain=domain)
    live.open()
    yield live
    live.close()


def ready(backend: LiveBackend, serials: tuple[str, ...] | list[str]) -> bool:
    health = backend.health()
    return all(health[serial].state == CameraState.READY for serial in serials)


def capture(backend: LiveBackend) -> dict[str, Any]:
    return {r.serial: r.recording or r.error for r in backend.capture(1, FRAMES).results}


def one_of(image: np.ndarray, candidates: tuple[np.ndarray, ...]) -> bool:
    return any(image.shape == c.shape and np.array_equal(image, c) for c in candidates)


def test_a_twelve_camera_capture_is_bit_for_bit_what_the_hosts_serve(
    backend: LiveBackend, booth: BoothConfig, served: dict[str, Recording]
) -> None:
    wait_for(lambda: ready(backend, booth.serials), "all 12 cameras streaming over DDS")
    assert {d.serial for d in backend.list_devices()} == set(booth.serials)
    plan = backend.plan()
    assert plan is not None and plan.streaming == booth.serials, "DDS cameras stream: no USB budget applies"

    results = capture(backend)

    for serial in booth.serials:
        recording, expected = results[serial], served[serial]
        assert isinstance(recording, Recording), f"camera {serial}: {recording}"
        assert len(recording.depth.images) == FRAMES and recording.color is not None
        assert all(one_of(image, expected.depth.images) for image in recording.depth.images), serial
        assert all(one_of(image, expected.color.images) for image in recording.color.images), serial
        assert recording.depth_scale == pytest.approx(expected.depth_scale, rel=1e-6)
        assert recording.depth_intrinsics.fx == pytest.approx(expected.depth_intrinsics.fx, rel=1e-6)
        assert np.allclose(recording.color_from_depth, expected.color_from_depth, atol=1e-6)
        assert np.all(np.diff(recording.depth.frame_numbers) > 0)


def test_previews_read_the_newest_frame_and_start_or_stop_nothing(
    backend: LiveBackend, booth: BoothConfig, served: dict[str, Recording]
) -> None:
    before = {serial: (s.starts, s.stops) for serial, s in backend.streams().items()}

    frames = [backend.latest_frame(serial) for _ in range(3) for serial in booth.serials]

    assert all(frame is not None and one_of(frame.depth_raw, served[frame.serial].depth.images) for frame in frames)
    assert {serial: (s.starts, s.stops) for serial, s in backend.streams().items()} == before


def test_a_killed_host_is_reported_disconnected_and_the_others_capture_on(
    backend: LiveBackend, hosts: CameraHosts, booth: BoothConfig
) -> None:
    wait_for(lambda: ready(backend, booth.serials), "all cameras streaming")
    lost = hosts.groups[1]
    kill_hard(hosts, 1)

    wait_for(lambda: all(backend.health()[s].state == CameraState.DISCONNECTED for s in lost),
             f"cameras {', '.join(lost)} reported disconnected")
    results = capture(backend)

    for serial in booth.serials:
        if serial in lost:
            assert isinstance(results[serial], CameraUnavailableError) and serial in str(results[serial])
        else:
            assert isinstance(results[serial], Recording), f"camera {serial}: {results[serial]}"


def test_a_restarted_host_streams_and_captures_again(
    backend: LiveBackend, hosts: CameraHosts, booth: BoothConfig
) -> None:
    lost = hosts.groups[1]
    hosts.restart(1)

    wait_for(lambda: ready(backend, lost), "the restarted host's cameras streaming again")
    results = capture(backend)

    assert all(isinstance(results[s], Recording) for s in booth.serials), results
    streams = backend.streams()
    for serial in booth.serials:
        if serial not in lost:
            assert (streams[serial].starts, streams[serial].restarts) == (1, 0), f"camera {serial} was restarted"


def test_a_host_serving_depth_only_has_its_missing_colour_named(
    backend: LiveBackend, hosts: CameraHosts, booth_set: Path, domain: int, tmp_path: Path
) -> None:
    group = hosts.groups[3]
    depth_only = group[0]
    hosts.kill(3, signal.SIGTERM)  # a clean disconnect; its cameras leave the list at once
    wait_for(lambda: all(backend.health()[s].state == CameraState.DISCONNECTED for s in group), "host 3's cameras gone")
    root = tmp_path / "depth-only"
    (root / POSITION).mkdir(parents=True)
    (root / "booth.toml").write_bytes((booth_set / "booth.toml").read_bytes())
    recording = read_recording(booth_set / POSITION / f"{depth_only}.bag")
    write_bag(root / POSITION / f"{depth_only}.bag", Recording(recording.device, recording.depth_scale,
                                                            recording.depth_intrinsics, recording.depth, None, None))

    def named() -> Any:
        return (h := backend.health()[depth_only]).state == CameraState.FAILED and "colour" in h.detail and h

    with camera_hosts(root, [[depth_only]], domain, fps=FPS) as depth_host:
        if not wait_for_or_none(named, LISTED_S):
            # Once in a few full-suite runs the SDK never listed the new host's camera (the same serial
            # just left): a second host process, as systemd's Restart= would start, is listed
            depth_host.kill(0, signal.SIGTERM)
            depth_host.restart(0)
        health = wait_for(named, lambda: f"the depth-only camera named (its health: {backend.health()[depth_only]})")
        result = capture(backend)[depth_only]

    assert "colour" in health.action
    assert isinstance(result, CameraConfigError) and "colour" in str(result) and depth_only in str(result)

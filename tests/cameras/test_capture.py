"""The capture manager: durable sessions in the recording-set layout, summaries, and faults that
cost only the faulty camera (virtual booth and playback backends, one row of four cameras)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from cameras.booth_config import BOOTH_FILE, BoothConfig, load_booth_config
from cameras.capture import (
    CaptureManager,
    PositionCapture,
    SummaryLevel,
    next_position,
    sweep_temp_files,
    write_durably,
)
from cameras.db3_writer import write_db3
from cameras.errors import (
    BoothConfigError,
    CameraError,
    CameraUnavailableError,
    CaptureError,
    FrameTimeoutError,
)
from cameras.interface import CameraBackend, Fault, FaultKind
from cameras.isolation import IsolatedPool
from cameras.observation_cache import cache_path
from cameras.playback import read_recording
from cameras.playback_backend import PlaybackBackend
from cameras.recording import Recording
from cameras.recording_set import open_recording_set
from cameras.virtual_backend import VirtualBackend
from tests.cameras.test_backend_contract import SEED

FRAMES = 2
EXTRINSIC_ATOL = 1e-6  # librealsense stores extrinsics as float32; a round trip moves them by ~1e-7
FAULTY = "213622070102"


def capture_twice(scenario: Path, out: Path, summary: SummaryLevel) -> Path:
    """A session of two captures of height 1 from the virtual booth, at ``out``."""
    manager = CaptureManager(virtual(scenario), out, frames=FRAMES, summary=summary)
    for _ in range(2):
        manager.capture(1)
    return out


@pytest.fixture(scope="module")
def source_set(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> Path:
    """A recording set of two captures of height 1, itself captured from the virtual booth."""
    return capture_twice(scenario, tmp_path_factory.mktemp("sets") / "source", SummaryLevel.NONE)


def virtual(scenario: Path, faults: Sequence[Fault] = ()) -> VirtualBackend:
    backend = VirtualBackend(scenario, seed=SEED, faults=faults)
    backend.open()
    return backend


def playback(root: Path, pool: IsolatedPool, faults: Sequence[Fault] = ()) -> PlaybackBackend:
    backend = PlaybackBackend(root, faults=faults, pool=pool)
    backend.open()
    return backend


def temp_files(root: Path) -> list[Path]:
    return [path for path in root.rglob("*") if path.name.endswith(".tmp")]


def assert_same_frames(recording: Recording, expected: Recording) -> None:
    assert recording.serial == expected.serial
    assert len(recording.depth.images) == len(expected.depth.images)
    for got, want in zip(recording.depth.images, expected.depth.images, strict=True):
        assert np.array_equal(got, want)
    assert recording.color is not None and expected.color is not None
    for got, want in zip(recording.color.images, expected.color.images, strict=True):
        assert np.array_equal(got, want)
    assert recording.depth.frame_numbers == expected.depth.frame_numbers
    assert np.allclose(recording.color_from_depth, expected.color_from_depth, atol=EXTRINSIC_ATOL)
    got_k, want_k = recording.depth_intrinsics, expected.depth_intrinsics
    assert (got_k.width, got_k.height, got_k.model) == (want_k.width, want_k.height, want_k.model)
    assert np.allclose([got_k.fx, got_k.fy, got_k.ppx, got_k.ppy], [want_k.fx, want_k.fy, want_k.ppx, want_k.ppy])


def assert_others_complete(session: Path, position: str, booth: BoothConfig, failed: set[str]) -> None:
    for serial in booth.serials:
        path = session / position / f"{serial}.bag"
        if serial in failed:
            assert not path.exists(), f"{serial} failed yet has a file"
        else:
            assert len(read_recording(path).depth.images) == FRAMES
    assert temp_files(session) == []


# --------------------------------------------------------------------------------------------
# Sessions


def test_a_capture_is_a_recording_set_that_plays_back_the_same_arrays(tmp_path: Path, scenario: Path) -> None:
    session = tmp_path / "session"
    manager = CaptureManager(virtual(scenario), session, frames=FRAMES)

    result = manager.capture(1)

    assert result.position == "h01-c1" and result.source == "h01-c1"
    opened = open_recording_set(session)
    assert list(opened.positions) == ["h01-c1"]
    assert set(opened.positions["h01-c1"]) == set(opened.booth.serials)
    twin = {r.serial: r.recording for r in virtual(scenario).capture(1, FRAMES).results}  # same seed, same burst
    for serial, path in opened.positions["h01-c1"].items():
        expected = twin[serial]
        assert expected is not None
        assert_same_frames(read_recording(path), expected)
    assert temp_files(session) == []


def test_the_summary_reports_frames_fill_rate_and_three_faces(
    tmp_path: Path, scenario: Path, read_pool: IsolatedPool
) -> None:
    manager = CaptureManager(virtual(scenario), tmp_path / "s", frames=FRAMES, summary=SummaryLevel.FACES,
                             extractor=read_pool)  # in worker processes, as the service extracts
    result = manager.capture(1)

    assert [c.serial for c in result.cameras] == list(load_booth_config(tmp_path / "s" / BOOTH_FILE).serials)
    for camera in result.cameras:
        assert camera.frames_kept == FRAMES and 0.5 < camera.depth_fill_rate <= 1.0
        assert camera.cube_seen and camera.three_faces, camera.note
        assert camera.error is None and camera.path is not None and camera.path.is_file()
        assert cache_path(camera.path).is_file()  # the extraction, kept for the calibration

    quick = CaptureManager(virtual(scenario), tmp_path / "q", frames=1, summary=SummaryLevel.SEGMENTATION).capture(1)
    assert all(c.cube_seen and c.three_faces is None for c in quick.cameras)


def test_positions_are_named_by_height_and_capture_and_booth_toml_is_written_once(
    tmp_path: Path, scenario: Path
) -> None:
    session = tmp_path / "session"
    backend = virtual(scenario)
    manager = CaptureManager(backend, session, frames=1, summary=SummaryLevel.NONE)

    names = [manager.capture(1).position for _ in range(2)]
    booth_text = (session / BOOTH_FILE).read_text()

    assert names == ["h01-c1", "h01-c2"]
    assert load_booth_config(session / BOOTH_FILE).rows == backend.booth.rows
    (session / "h03-c4").mkdir()
    assert next_position(session, 3) == "h03-c5" and next_position(session, 2) == "h02-c1"
    with pytest.raises(CameraError, match="all 2 captures of height 1 are used"):
        manager.capture(1)
    assert sorted(p.name for p in session.iterdir()) == [BOOTH_FILE, "h01-c1", "h01-c2", "h03-c4"]
    assert (session / BOOTH_FILE).read_text() == booth_text


def test_a_session_of_another_booth_is_refused(tmp_path: Path, scenario: Path) -> None:
    session = tmp_path / "session"
    session.mkdir()
    (session / BOOTH_FILE).write_text('[[rows]]\ncameras = ["111111111111"]\n')

    with pytest.raises(BoothConfigError, match="another booth"):
        CaptureManager(virtual(scenario), session).capture(1)


def test_playback_captures_from_bag_and_db3_sets(
    tmp_path: Path, scenario: Path, source_set: Path, read_pool: IsolatedPool
) -> None:
    db3_set = tmp_path / "db3"
    (db3_set / "h01-c1").mkdir(parents=True)
    shutil.copy(source_set / BOOTH_FILE, db3_set / BOOTH_FILE)
    for result in virtual(scenario).capture(1, FRAMES).results:
        assert result.recording is not None
        write_db3(db3_set / "h01-c1" / f"{result.serial}.db3", result.recording)  # librealsense's own recorder
    for name, source in (("bag", source_set), ("db3", db3_set)):
        session = tmp_path / f"from-{name}"

        result = CaptureManager(playback(source, read_pool), session, frames=FRAMES, summary=SummaryLevel.NONE).capture(
            1
        )

        assert result.source == "h01-c1" and len(result.written) == 4
        for serial in result.written:
            suffix = ".bag" if name == "bag" else ".db3"
            original = read_recording(source / "h01-c1" / f"{serial}{suffix}")
            assert_same_frames(read_recording(session / "h01-c1" / f"{serial}.bag"), original)


# --------------------------------------------------------------------------------------------
# Faults: a clear error naming the camera; everyone else on disk and complete; no temp files


@pytest.mark.parametrize(
    ("fault", "error_type", "words"),
    [
        (Fault(FAULTY, FaultKind.VANISH, after_frames=1), CameraUnavailableError, "disconnected after 1 of 2"),
        (Fault(FAULTY, FaultKind.TIMEOUT, after_frames=1), FrameTimeoutError, "no frame within"),
        (Fault(FAULTY, FaultKind.MISSING), CameraUnavailableError, "not connected"),
    ],
    ids=["vanish-mid-burst", "frame-timeout", "missing"],
)
@pytest.mark.parametrize("backend_kind", ["virtual", "playback"])
def test_an_injected_fault_costs_only_its_camera(
    tmp_path: Path,
    scenario: Path,
    source_set: Path,
    read_pool: IsolatedPool,
    backend_kind: str,
    fault: Fault,
    error_type: type[Exception],
    words: str,
) -> None:
    backend: CameraBackend = (
        virtual(scenario, [fault]) if backend_kind == "virtual" else playback(source_set, read_pool, [fault])
    )
    session = tmp_path / "session"

    with pytest.raises(CaptureError) as caught:
        CaptureManager(backend, session, frames=FRAMES, summary=SummaryLevel.NONE).capture(1)

    error = caught.value
    assert set(error.failures) == {FAULTY}
    assert isinstance(error.failures[FAULTY], error_type) and words in str(error.failures[FAULTY])
    assert f"camera {FAULTY}" in str(error) and "1 of 4 cameras failed" in str(error)
    result = error.result
    assert isinstance(result, PositionCapture) and result.failed == (FAULTY,) and len(result.written) == 3
    assert_others_complete(session, result.position, backend.booth, {FAULTY})


@pytest.mark.parametrize("damage", ["corrupt", "truncated", "deleted"])
def test_a_damaged_recording_costs_only_its_camera(
    tmp_path: Path, source_set: Path, read_pool: IsolatedPool, damage: str
) -> None:
    source = tmp_path / "source"
    shutil.copytree(source_set, source)
    victim = source / "h01-c1" / f"{FAULTY}.bag"
    data = bytearray(victim.read_bytes())
    if damage == "corrupt":
        middle = len(data) // 2
        data[middle : middle + 4096] = bytes(4096)  # zeros over chunk data: lz4 or the record headers break
        victim.write_bytes(bytes(data))
    elif damage == "truncated":
        victim.write_bytes(bytes(data[: len(data) * 2 // 3]))
    else:
        victim.unlink()
    session = tmp_path / "session"

    with pytest.raises(CaptureError) as caught:
        CaptureManager(playback(source, read_pool), session, frames=FRAMES, summary=SummaryLevel.NONE).capture(1)

    assert set(caught.value.failures) == {FAULTY}
    message = str(caught.value.failures[FAULTY])
    assert FAULTY in message
    assert ("holds no recording" in message) if damage == "deleted" else (f"{FAULTY}.bag" in message)
    assert_others_complete(session, "h01-c1", load_booth_config(source / BOOTH_FILE), {FAULTY})


def test_when_every_camera_fails_no_position_is_left_and_its_name_stays_free(tmp_path: Path, scenario: Path) -> None:
    booth = VirtualBackend(scenario, seed=SEED).booth
    backend = virtual(scenario, [Fault(serial, FaultKind.MISSING, until_capture=2) for serial in booth.serials])
    session = tmp_path / "session"
    manager = CaptureManager(backend, session, frames=1, summary=SummaryLevel.NONE)

    with pytest.raises(CaptureError) as caught:
        manager.capture(1)

    assert set(caught.value.failures) == set(booth.serials)
    assert not (session / "h01-c1").exists()
    assert manager.capture(1).position == "h01-c1"


# --------------------------------------------------------------------------------------------
# Durable writes


def test_a_failed_write_leaves_neither_the_file_nor_its_temp(tmp_path: Path) -> None:
    target = tmp_path / "213622070101.bag"

    def half_then_fail(temp: Path) -> None:
        temp.write_bytes(b"half a recording")
        raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space left"):
        write_durably(target, half_then_fail)

    assert list(tmp_path.iterdir()) == []
    write_durably(target, lambda temp: temp.write_bytes(b"whole"))
    assert target.read_bytes() == b"whole"
    with pytest.raises(CameraError, match="refusing to overwrite"):
        write_durably(target, lambda temp: temp.write_bytes(b"again"))


def test_temp_files_of_an_interrupted_capture_are_swept(tmp_path: Path) -> None:
    (tmp_path / "h01-c1").mkdir()
    stray = tmp_path / "h01-c1" / ".213622070101.bag.4242.tmp"
    stray.write_bytes(b"partial")
    kept = tmp_path / "h01-c1" / "213622070102.bag"
    kept.write_bytes(b"whole")

    assert sweep_temp_files(tmp_path) == [stray]
    assert not stray.exists() and kept.exists()

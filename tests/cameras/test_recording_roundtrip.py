"""Recordings written by our writers play back through pyrealsense2 unchanged, in both formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cameras.bag_writer import write_bag
from cameras.db3_writer import write_db3
from cameras.errors import RecordingError
from cameras.playback import read_recording, read_recordings
from tests.conftest import make_recording

WRITERS = {"bag": write_bag, "db3": write_db3}
FLOAT32_RELATIVE = 1e-6  # librealsense stores intrinsics and depth units as float32


def _assert_same_intrinsics(actual, expected) -> None:
    assert (actual.width, actual.height, actual.model) == (expected.width, expected.height, expected.model)
    got = [actual.fx, actual.fy, actual.ppx, actual.ppy, *actual.coeffs]
    want = [expected.fx, expected.fy, expected.ppx, expected.ppy, *expected.coeffs]
    np.testing.assert_allclose(got, want, rtol=FLOAT32_RELATIVE, atol=1e-9)


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_written_recording_plays_back_identically(tmp_path: Path, rng: np.random.Generator, fmt: str) -> None:
    recording = make_recording(rng, frames=3)
    path = tmp_path / f"{recording.serial}.{fmt}"
    WRITERS[fmt](path, recording)

    played = read_recording(path)

    assert played.serial == recording.serial
    assert played.device.name == recording.device.name
    assert played.device.firmware == recording.device.firmware
    assert played.depth_scale == pytest.approx(recording.depth_scale, rel=FLOAT32_RELATIVE)
    for stream, original in ((played.depth, recording.depth), (played.color, recording.color)):
        assert len(stream.images) == len(original.images), "playback lost frames"
        for got, want in zip(stream.images, original.images, strict=True):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_allclose(stream.timestamps_ms, original.timestamps_ms, atol=1e-3)
        assert stream.frame_numbers == original.frame_numbers
        assert stream.timestamp_domain == "hardware_clock"
    _assert_same_intrinsics(played.depth_intrinsics, recording.depth_intrinsics)
    _assert_same_intrinsics(played.color_intrinsics, recording.color_intrinsics)
    np.testing.assert_allclose(played.color_from_depth, recording.color_from_depth, atol=1e-6)


def test_recording_without_colour_stream_round_trips(tmp_path: Path, rng: np.random.Generator) -> None:
    full = make_recording(rng, frames=1)
    depth_only = type(full)(full.device, full.depth_scale, full.depth_intrinsics, full.depth, None, None)
    write_bag(tmp_path / "d.bag", depth_only)

    played = read_recording(tmp_path / "d.bag")

    assert played.color is None and played.color_intrinsics is None
    assert played.frames()[0].color_rgb is None
    np.testing.assert_array_equal(played.depth.images[0], full.depth.images[0])


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_writers_refuse_to_overwrite(tmp_path: Path, rng: np.random.Generator, fmt: str) -> None:
    path = tmp_path / f"x.{fmt}"
    path.write_bytes(b"precious")
    with pytest.raises(RecordingError, match="refusing to overwrite"):
        WRITERS[fmt](path, make_recording(rng, frames=1))
    assert path.read_bytes() == b"precious"


def test_unreadable_files_name_the_file(tmp_path: Path) -> None:
    garbage = tmp_path / "broken.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    with pytest.raises(RecordingError, match=r"broken\.bag"):
        read_recording(garbage)
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "missing.bag")
    with pytest.raises(RecordingError, match="not a RealSense recording"):
        (tmp_path / "notes.txt").write_text("hello")
        read_recording(tmp_path / "notes.txt")


def test_reading_many_files_in_worker_processes_reports_each(tmp_path: Path, rng: np.random.Generator) -> None:
    good = tmp_path / "good.bag"
    write_bag(good, make_recording(rng, frames=1))
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"not a bag")

    results = read_recordings([good, bad], workers=2)

    assert results[good].serial == "213622070101"
    assert isinstance(results[bad], RecordingError) and "bad.bag" in str(results[bad])


def test_real_d435_recording_is_read_as_its_readme_describes(real_d435_bag: Path) -> None:
    recording = read_recording(real_d435_bag)

    assert recording.serial == "728612070259"
    assert recording.device.name == "Intel RealSense D435"
    assert recording.device.firmware == "05.09.14.00"
    assert len(recording.depth.images) == 2 and len(recording.color.images) == 1
    assert recording.depth.images[0].shape == (480, 640) and recording.depth.images[0].dtype == np.uint16
    assert recording.color.images[0].shape == (480, 640, 3)
    assert recording.depth_intrinsics.fx == pytest.approx(390.431, abs=1e-3)
    assert recording.color_intrinsics.fy == pytest.approx(613.419, abs=1e-3)
    assert np.linalg.norm(recording.color_from_depth[:3, 3]) * 1000 == pytest.approx(14.3, abs=0.1)
    valid = recording.depth.images[0] > 0
    assert 0.9 < valid.mean() < 0.96
    assert np.median(recording.depth.images[0][valid]) * recording.depth_scale == pytest.approx(1.48, abs=0.05)


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_a_recording_in_a_folder_named_with_uri_characters_is_read(
    tmp_path: Path, rng: np.random.Generator, fmt: str
) -> None:
    recording = make_recording(rng, frames=2)
    folder = tmp_path / "booth #2 ?50% copy"
    folder.mkdir()
    path = folder / f"{recording.serial}.{fmt}"
    WRITERS[fmt](path, recording)

    played = read_recording(path)

    assert played.serial == recording.serial and len(played.depth.images) == 2

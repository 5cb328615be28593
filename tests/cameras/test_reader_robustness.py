"""The reader copes with what real recordings contain, and names the file when it cannot."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration.camera_model import Distortion, Intrinsics
from calibration.rgbd import INVALID_DEPTH_RAW
from cameras.bag_writer import VideoStream, write_bag
from cameras.errors import RecordingError
from cameras.inspect import inspect_recording
from cameras.playback import read_recording, read_recordings
from cameras.recording import StreamFrames
from tests.conftest import make_recording


def test_colour_at_another_resolution_than_depth(tmp_path: Path, rng: np.random.Generator) -> None:
    recording = make_recording(rng, frames=1, depth_size=(1280, 720), color_size=(1920, 1080))
    write_bag(tmp_path / "a.bag", recording)

    played = read_recording(tmp_path / "a.bag")

    assert played.depth.images[0].shape == (720, 1280)
    assert played.color.images[0].shape == (1080, 1920, 3)
    assert (played.color_intrinsics.width, played.color_intrinsics.height) == (1920, 1080)
    np.testing.assert_array_equal(played.color.images[0], recording.color.images[0])


def test_inverse_brown_conrady_and_system_time(tmp_path: Path, rng: np.random.Generator) -> None:
    recording = make_recording(rng, frames=2)
    system_time = replace(recording.depth, timestamps_ms=(1.7e12, 1.7e12 + 33.0), timestamp_domain="system_time")
    write_bag(tmp_path / "a.bag", replace(recording, depth=system_time))

    played = read_recording(tmp_path / "a.bag")

    assert played.color_intrinsics.model is Distortion.INVERSE_BROWN_CONRADY
    assert played.depth.timestamp_domain == "system_time"
    assert played.depth.timestamps_ms == pytest.approx((1.7e12, 1.7e12 + 33.0))


def test_stream_with_fewer_frames_pairs_each_depth_with_nearest_colour(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    recording = make_recording(rng, frames=3)
    one_colour = StreamFrames(recording.color.images[1:2], (1034.0,), (41,), fps=30)
    write_bag(tmp_path / "a.bag", replace(recording, color=one_colour))

    played = read_recording(tmp_path / "a.bag")
    frames = played.frames()

    assert len(played.depth.images) == 3 and len(played.color.images) == 1
    assert [f.color_frame_number for f in frames] == [41, 41, 41]


def test_saturated_depth_is_read_and_treated_as_no_data(tmp_path: Path, rng: np.random.Generator) -> None:
    recording = make_recording(rng, frames=1)
    depth = recording.depth.images[0].copy()
    depth[:10] = INVALID_DEPTH_RAW
    write_bag(tmp_path / "a.bag", replace(recording, depth=replace(recording.depth, images=(depth,))))

    frame = read_recording(tmp_path / "a.bag").frames()[0]

    assert (frame.depth_raw[:10] == INVALID_DEPTH_RAW).all()
    assert (frame.depth_m[:10] == 0).all() and (frame.depth_m[10:][frame.depth_raw[10:] > 0] > 0).all()


def test_extra_infrared_stream_is_ignored(tmp_path: Path, rng: np.random.Generator) -> None:
    recording = make_recording(rng, frames=2)
    size = recording.depth_intrinsics
    infrared = VideoStream(
        0,
        "Infrared_1",
        "mono8",
        StreamFrames(
            tuple(rng.integers(0, 255, (size.height, size.width), dtype=np.uint8) for _ in range(2)),
            (1000.0, 1033.25),
            (7, 8),
            fps=30,
        ),
        Intrinsics(size.width, size.height, size.fx, size.fy, size.ppx, size.ppy),
    )
    write_bag(tmp_path / "a.bag", recording, extra_streams=[infrared])

    played = read_recording(tmp_path / "a.bag")
    kinds = [s.kind for s in inspect_recording(tmp_path / "a.bag").streams]

    assert "Infrared" in kinds
    np.testing.assert_array_equal(played.depth.images[1], recording.depth.images[1])
    assert played.color.images[0].shape[2] == 3


@pytest.mark.parametrize("keep_fraction", [0.5, 0.9])
def test_truncated_or_unindexed_bag_gives_an_error_naming_the_file(
    tmp_path: Path, rng: np.random.Generator, keep_fraction: float
) -> None:
    whole = tmp_path / "whole.bag"
    write_bag(whole, make_recording(rng, frames=2))
    data = whole.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * keep_fraction)])  # the index sits at the end: it is gone

    results = read_recordings([cut], workers=1)

    assert isinstance(results[cut], RecordingError)
    assert "cut.bag" in str(results[cut])


@pytest.mark.parametrize("fmt", ["bag", "db3"])
def test_every_frame_is_read_whichever_stream_comes_first(tmp_path: Path, rng: np.random.Generator, fmt: str) -> None:
    """librealsense loses a stream's leading frame under some playback orders; the reader must not."""
    from cameras.db3_writer import write_db3  # noqa: PLC0415

    recording = make_recording(rng, frames=2)
    colour_first = replace(
        recording,
        depth=replace(recording.depth, timestamps_ms=(1010.0, 1043.0)),
        color=replace(recording.color, timestamps_ms=(1000.0, 1033.0)),
    )
    same_time = replace(
        recording,
        depth=replace(recording.depth, images=recording.depth.images[:1], timestamps_ms=(1000.0,), frame_numbers=(1,)),
        color=replace(recording.color, images=recording.color.images[:1], timestamps_ms=(1000.0,), frame_numbers=(1,)),
    )
    writer = write_bag if fmt == "bag" else write_db3
    for index, case in enumerate([colour_first, same_time] * 3):
        path = tmp_path / f"{index}.{fmt}"
        writer(path, case)
        played = read_recording(path)
        assert played.depth.timestamps_ms == pytest.approx(case.depth.timestamps_ms)
        assert played.color.timestamps_ms == pytest.approx(case.color.timestamps_ms)
        for got, want in zip(played.color.images, case.color.images, strict=True):
            np.testing.assert_array_equal(got, want)

"""The stillness check of a live capture, on data it was not built from: a real D435's consecutive
frames of a still scene (real noise), the virtual booth's captures, and moves made on real frames.

Its model is the physics of stereo: depth noise grows with the square of the distance, so the
same few millimetres are a move at 0.75 m and noise at 1.75 m.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from calibration.rgbd import RGBDFrame
from cameras.errors import CameraDeviceError
from cameras.live.stillness import (
    MOVED_FRACTION,
    check_recordings,
    check_stillness,
    compare_depths,
    depth_noise_m,
    motion_failures,
)
from cameras.playback import read_recording
from cameras.recording import Recording
from cameras.virtual_backend import VirtualBackend

REAL_D435 = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "realsense" / \
    "d435_single_depth_color_640x480.bag"
SEED = 11
D435_BASELINE_M = 0.050


@pytest.fixture(scope="module")
def real_frames() -> tuple[RGBDFrame, RGBDFrame]:
    """Two consecutive depth frames of a still scene from a physical D435 (frames 169 and 170)."""
    if not REAL_D435.is_file():
        pytest.skip(f"the real D435 recording is not at {REAL_D435}")
    recording = read_recording(REAL_D435)
    first, last = recording.frames()[:2]
    assert first.depth_frame_number + 1 == last.depth_frame_number
    return first, last


@pytest.fixture(scope="module")
def virtual_captures(scenario: Path) -> tuple[dict[str, Recording], dict[str, Recording]]:
    """Two captures of one cube height from the contract booth (two frames each; the cube placed anew)."""
    backend = VirtualBackend(scenario, seed=SEED)
    backend.open()
    try:
        captures = [{r.serial: r.recording for r in backend.capture(1, 2).results} for _ in range(2)]
    finally:
        backend.close()
    assert all(recording is not None for capture in captures for recording in capture.values())
    return captures[0], captures[1]  # type: ignore[return-value]


def shifted(frame: RGBDFrame, region: np.ndarray, shift_m: float) -> RGBDFrame:
    depth = frame.depth_raw.astype(np.int64)
    depth[region & (depth > 0)] += round(shift_m / frame.depth_scale)
    return dataclasses.replace(frame, depth_raw=depth.astype(np.uint16))


def test_stereo_depth_noise_grows_with_the_square_of_the_distance() -> None:
    near = depth_noise_m(1.0, focal_px=430.0, baseline_m=D435_BASELINE_M)
    far = depth_noise_m(2.0, focal_px=430.0, baseline_m=D435_BASELINE_M)

    assert far == pytest.approx(4 * near)
    assert 0.015 < far < 0.025, "a D435 at 848 px width: close to 2 % of 2 m, as Intel specifies"


def test_a_real_cameras_still_scene_is_still(real_frames: tuple[RGBDFrame, RGBDFrame]) -> None:
    first, last = real_frames
    everything = (first.depth_raw > 0) & (last.depth_raw > 0)

    check = compare_depths(first, last, everything, D435_BASELINE_M)

    assert check.checked and not check.moved, check.describe()
    assert check.changed_fraction < MOVED_FRACTION / 3, "real frame-to-frame noise stays far inside the model"
    assert check.pixels > 200_000


def test_the_same_millimetres_are_a_move_near_and_noise_far(real_frames: tuple[RGBDFrame, RGBDFrame]) -> None:
    first, last = real_frames
    depth = first.depth_m
    valid = (first.depth_raw > 0) & (last.depth_raw > 0)
    near, far = valid & (depth > 0.5) & (depth < 1.0), valid & (depth > 1.5) & (depth < 2.0)
    shift_m = 0.006

    near_check = compare_depths(first, shifted(last, near, shift_m), near, D435_BASELINE_M)
    far_check = compare_depths(first, shifted(last, far, shift_m), far, D435_BASELINE_M)

    assert near_check.moved, near_check.describe()
    assert not far_check.moved, far_check.describe()
    assert near_check.noise_m < shift_m < far_check.noise_m


def test_the_virtual_booths_cube_still_within_a_capture_and_moved_between_captures(
    virtual_captures: tuple[dict[str, Recording], dict[str, Recording]],
) -> None:
    first_capture, second_capture = virtual_captures

    for serial, recording in first_capture.items():
        frames = recording.frames()
        still = check_stillness(frames[0], frames[-1])
        moved = check_stillness(frames[0], second_capture[serial].frames()[-1])
        assert still.checked and not still.moved, f"{serial}: {still.describe()}"
        assert moved.moved, f"{serial}: {moved.describe()}"


def test_a_sideways_move_of_a_few_pixels_is_a_move(
    virtual_captures: tuple[dict[str, Recording], dict[str, Recording]],
) -> None:
    recording = next(iter(virtual_captures[0].values()))
    frames = recording.frames()
    last = frames[-1]
    nudged = dataclasses.replace(last, depth_raw=np.roll(last.depth_raw, 4, axis=1),
                                 color_rgb=np.roll(last.color_rgb, 4, axis=1))

    check = check_stillness(frames[0], nudged)

    assert check.moved and check.changed_fraction > MOVED_FRACTION, check.describe()


def test_no_cube_or_one_frame_is_not_checked(
    virtual_captures: tuple[dict[str, Recording], dict[str, Recording]],
) -> None:
    serial, recording = next(iter(virtual_captures[0].items()))
    first, last = recording.frames()[0], recording.frames()[-1]
    grey = dataclasses.replace(first, color_rgb=np.full_like(first.color_rgb, 128))
    single = dataclasses.replace(recording, depth=dataclasses.replace(
        recording.depth, images=recording.depth.images[:1], timestamps_ms=recording.depth.timestamps_ms[:1],
        frame_numbers=recording.depth.frame_numbers[:1]))

    no_cube = check_stillness(grey, last)

    assert not no_cube.checked and "no cube" in no_cube.reason and not no_cube.moved
    assert not check_recordings({serial: single})[serial].checked


def test_a_moved_cube_fails_every_camera_and_names_those_that_saw_it(
    virtual_captures: tuple[dict[str, Recording], dict[str, Recording]],
) -> None:
    first_capture, second_capture = virtual_captures
    serials = sorted(first_capture)
    moved_serial = serials[0]
    mixed = dict(first_capture)
    recording = first_capture[moved_serial]
    other = second_capture[moved_serial]
    mixed[moved_serial] = dataclasses.replace(
        recording,
        depth=dataclasses.replace(recording.depth, images=(recording.depth.images[0], other.depth.images[-1])),
        color=dataclasses.replace(recording.color, images=(recording.color.images[0], other.color.images[-1])),
    )
    outcomes: dict[str, Recording | CameraDeviceError] = {**mixed, "000000000000": CameraDeviceError("0", "gone")}

    checks = check_recordings(mixed)
    failures = motion_failures(outcomes, checks)

    assert [serial for serial, check in checks.items() if check.moved] == [moved_serial]
    assert set(failures) == set(serials), "no camera keeps frames of a cube that moved"
    assert "the cube's depth" in failures[moved_serial].message
    assert all(f"seen by cameras {moved_serial}" in failures[s].message for s in serials[1:])
    assert motion_failures(first_capture, check_recordings(first_capture)) == {}

"""Previews draw a camera's newest frame at once and its cube check in the background: a live page
never waits for a check (but a camera's first), a simulated booth's frame waits for its own."""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np
import pytest

import service.previews
from calibration.features import FeatureParams
from calibration.rgbd import RGBDFrame
from service.previews import CubeCheck, PreviewChecks, frame_key
from tests.conftest import make_recording

DEADLINE_S = 30.0


@pytest.fixture
def frames(rng: np.random.Generator) -> list[RGBDFrame]:
    """Four consecutive frames of one camera (the colour image the same size as depth)."""
    recording = make_recording(rng, frames=4, depth_size=(64, 48), color_size=(64, 48))
    return recording.frames()


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class SlowChecks:
    """check_cube replaced: each check waits for ``release`` and reports its frame's number as the note."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.started: list[int] = []

    def __call__(self, frame: RGBDFrame, *args: Any) -> CubeCheck:
        self.started.append(frame.depth_frame_number)
        assert self.release.wait(DEADLINE_S)
        region = np.zeros(frame.color_rgb.shape[:2], dtype=bool)
        region[10:20, 10:20] = True
        return CubeCheck(frame_key(frame), region, True, f"frame {frame.depth_frame_number}")


def test_a_live_preview_shows_the_newest_frame_with_the_last_finished_check(
    frames: list[RGBDFrame], monkeypatch: pytest.MonkeyPatch
) -> None:
    slow, clock = SlowChecks(), Clock()
    monkeypatch.setattr(service.previews, "check_cube", slow)
    checks = PreviewChecks(FeatureParams(), 0.25, clock)
    try:
        slow.release.set()
        first = checks.preview(frames[0], wait=False)  # a camera's first preview waits for its first check
        assert first.three_faces and first.note == f"frame {frames[0].depth_frame_number}"
        assert checks.preview(frames[1], wait=False).note == first.note
        assert len(slow.started) == 1, "checked again only after CHECK_INTERVAL_S"

        slow.release.clear()
        clock.now += service.previews.CHECK_INTERVAL_S
        newer = checks.preview(frames[1], wait=False)  # returns while the newer frame's check runs
        assert newer.note == first.note and newer.cube_seen, "the last finished check's verdict"
        assert newer.jpeg != first.jpeg or np.array_equal(frames[0].color_rgb, frames[1].color_rgb)
        clock.now += service.previews.CHECK_INTERVAL_S
        checks.preview(frames[2], wait=False)
        wanted = [frames[0].depth_frame_number, frames[1].depth_frame_number]
        deadline = time.monotonic() + DEADLINE_S
        while slow.started != wanted and time.monotonic() < deadline:  # the check starts in its worker
            time.sleep(0.01)
        assert slow.started == wanted, "one check at a time: frame 2's waits for frame 1's"
    finally:
        slow.release.set()
        checks.close()


def test_no_check_starts_while_a_capture_holds_the_cpu(
    frames: list[RGBDFrame], monkeypatch: pytest.MonkeyPatch
) -> None:
    slow, clock = SlowChecks(), Clock()
    slow.release.set()
    monkeypatch.setattr(service.previews, "check_cube", slow)
    checks = PreviewChecks(FeatureParams(), 0.25, clock)
    try:
        checks.preview(frames[0], wait=False)
        with checks.held():
            clock.now += 10
            during = checks.preview(frames[1], wait=False)
        assert len(slow.started) == 1 and during.three_faces, "drawn with the last check, none started"
        clock.now += 10
        checks.preview(frames[2], wait=False)
        deadline = time.monotonic() + DEADLINE_S
        while len(slow.started) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(slow.started) == 2, "checks resume after the capture"
    finally:
        checks.close()


def test_a_simulated_frame_waits_for_its_own_check(frames: list[RGBDFrame], monkeypatch: pytest.MonkeyPatch) -> None:
    slow = SlowChecks()
    slow.release.set()
    monkeypatch.setattr(service.previews, "check_cube", slow)
    checks = PreviewChecks(FeatureParams(), 0.25)
    try:
        checks.preview(frames[0], wait=True)
        captured_anew = checks.preview(frames[3], wait=True)

        assert captured_anew.note == f"frame {frames[3].depth_frame_number}"
        again = checks.preview(frames[3], wait=True)
        assert again is captured_anew, "an unchanged frame is neither checked nor drawn again"
        assert slow.started.count(frames[3].depth_frame_number) == 1
    finally:
        checks.close()


def test_a_real_check_finds_no_cube_in_noise(frames: list[RGBDFrame]) -> None:
    checks = PreviewChecks(FeatureParams(), 0.25)
    try:
        preview = checks.preview(dataclasses.replace(frames[0]), wait=True)
    finally:
        checks.close()

    assert preview.jpeg.startswith(b"\xff\xd8") and not preview.three_faces and preview.note

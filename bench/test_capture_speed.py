"""Issue 6's bound: capture 12 cameras x 4 frames at 848 x 480 from recordings and write them
durably (temp file, fsync, rename, fsync of the folder) in at most 3 s (run: pytest bench -m bench -s).

The source is a standard-booth recording set of two captures of one height, 4 frames per camera.
The backend is opened (its reader processes started) and the first capture taken before the
clock starts, as the service keeps both its readers and its extraction workers between captures;
the second capture is timed. The figure also records that start-up and each summary level. The bound
is checked for the capture manager's default summary (segmentation) and for the service's
three-face summary (the calibration's whole feature extraction per camera, in two worker processes
kept between captures, its result kept for the calibration).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bench.conftest import record
from cameras.capture import CaptureManager, SummaryLevel
from cameras.isolation import IsolatedPool
from cameras.playback_backend import PlaybackBackend
from cameras.recording_set import open_recording_set
from cameras.synth import synthesize
from service.pipeline import booth_feature_params

pytestmark = pytest.mark.bench

CAPTURE_BUDGET_S = 3.0
FRAMES = 4
CAMERAS = 12
ONE_POSITION = """\
base = "standard"
name = "capture-speed"
frames_per_position = 4
[cube]
heights_m = [1.50]
captures_per_height = 2
"""


@pytest.fixture(scope="module")
def one_position_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("capture-speed")
    scenario = folder / "scenario.toml"
    scenario.write_text(ONE_POSITION, encoding="utf-8")
    synthesize(folder / "set", scenario=str(scenario), seed=1)
    return folder / "set"


def timed_capture(source: Path, session: Path, summary: SummaryLevel) -> tuple[float, float, int]:
    """(open and first capture s, second capture s, cameras written by the second)."""
    backend = PlaybackBackend(source, workers=2)
    extractor = IsolatedPool(workers=2)
    try:
        started = time.perf_counter()
        backend.open()
        manager = CaptureManager(backend, session, frames=FRAMES, summary=summary,
                                 feature_params=booth_feature_params(backend.booth), extractor=extractor)
        manager.capture(1)
        warm = time.perf_counter()
        result = manager.capture(1)
        return warm - started, time.perf_counter() - warm, len(result.written)
    finally:
        backend.close()
        extractor.shutdown()


def test_capturing_twelve_cameras_from_recordings_is_fast(one_position_set: Path, tmp_path: Path) -> None:
    figures: dict[str, float] = {}
    for summary in (SummaryLevel.NONE, SummaryLevel.SEGMENTATION, SummaryLevel.FACES):
        open_s, capture_s, written = timed_capture(one_position_set, tmp_path / summary.value, summary)
        assert written == CAMERAS
        figures[f"open_and_first_s[{summary}]"] = round(open_s, 2)
        figures[f"capture_s[{summary}]"] = round(capture_s, 2)
    session = open_recording_set(tmp_path / SummaryLevel.FACES.value)
    assert len(session.positions["h01-c2"]) == CAMERAS
    record("capture_speed", {"cameras": CAMERAS, "frames": FRAMES, "resolution": "848x480", **figures})
    assert figures[f"capture_s[{SummaryLevel.SEGMENTATION}]"] <= CAPTURE_BUDGET_S, "the manager's default level"
    assert figures[f"capture_s[{SummaryLevel.FACES}]"] <= CAPTURE_BUDGET_S, "the service's level"

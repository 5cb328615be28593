"""Every recording the project writes plays in ``rs.pipeline`` (users' scripts, the RealSense
Viewer), and the project's own reader still returns exactly the burst, lead frames left out."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cameras.container import MIN_PIPELINE_FRAMES, container_facts, lead_frames_for, with_lead_frames
from cameras.errors import RecordingError
from cameras.isolation import map_isolated
from cameras.playback import burst_of, read_recording
from cameras.synth import synthesize
from tests.conftest import make_recording

SEED = 5
# the quick booth's one-frame bursts, one capture per height, at a small image size so 2 x 48 files render fast
SCENARIO = """base = "quick"
name = "pipeline-playback"
[cube]
captures_per_height = 1
[depth]
width = 96
height = 64
[color]
width = 96
height = 64
"""
RETRIES = 2  # a file's runs after its first
FIRST_FRAMESET_WAIT_MS = 10_000  # non-real-time playback delivers at once; 10 s covers a loaded machine


def pipeline_gives_a_frameset(path: Path) -> bool:
    """Whether ``rs.pipeline`` playback gives a frameset with depth and colour of a file (run in a
    worker process); the first one settles it, so no file is played to its end."""
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK only in the worker

    pipeline, config = rs.pipeline(), rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    profile = pipeline.start(config)
    profile.get_device().as_playback().set_real_time(False)
    try:
        while True:
            received, frames = pipeline.try_wait_for_frames(FIRST_FRAMESET_WAIT_MS)
            if not received:
                return False
            if frames.get_depth_frame() and frames.get_color_frame():
                return True
    finally:
        pipeline.stop()


@pytest.fixture(scope="module", params=["bag", "db3"])
def recordings(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp(f"pipeline-{request.param}")
    scenario = folder / "scenario.toml"
    scenario.write_text(SCENARIO, encoding="utf-8")
    synthesize(folder / "set", scenario=str(scenario), seed=SEED, recording_format=request.param)
    return sorted((folder / "set").rglob(f"*.{request.param}"))


def test_every_recording_gives_a_frameset_through_rs_pipeline(recordings: list[Path]) -> None:
    assert len(recordings) == 48
    empty = _empty(recordings)
    # The SDK's playback crashes about once in 750 files and, rarely, drops every frameset of one
    # run (seen once in 192 files on CI, and twice in a row for one file on a loaded machine); a
    # user's script that tries again gets the file's frames.
    for _ in range(RETRIES):
        empty = _empty(empty)
    assert empty == [], f"{len(empty)} of {len(recordings)} files give no frameset in {RETRIES + 1} tries: " \
        f"{[p.name for p in empty]}"


def _empty(paths: list[Path]) -> list[Path]:
    """The files of ``paths`` that gave no frameset (or crashed the worker)."""
    if not paths:
        return []
    given = map_isolated(pipeline_gives_a_frameset, [(path,) for path in paths], 2)
    return [path for path, answer in zip(paths, given, strict=True) if answer is not True]


def test_the_reader_returns_exactly_the_burst(recordings: list[Path]) -> None:
    path = recordings[0]
    facts = container_facts(path)
    recording = read_recording(path)

    assert facts.lead_frames == MIN_PIPELINE_FRAMES - 1  # a one-frame burst
    assert facts.frame_counts == {"Depth_0": MIN_PIPELINE_FRAMES, "Color_0": MIN_PIPELINE_FRAMES}
    assert len(recording.depth.images) == len(recording.color.images) == 1


def test_lead_frames_precede_the_burst_and_are_left_out_again(rng: np.random.Generator) -> None:
    burst = make_recording(rng).depth
    led = with_lead_frames(burst, 2)

    assert len(led.images) == len(burst.images) + 2 and led.images[0] is burst.images[0]
    assert list(led.timestamps_ms[:3]) == pytest.approx(
        [burst.timestamps_ms[0] - 2000 / burst.fps, burst.timestamps_ms[0] - 1000 / burst.fps, burst.timestamps_ms[0]])
    assert burst_of(Path("x.bag"), led, 2).timestamps_ms == burst.timestamps_ms
    assert lead_frames_for(4) == 0 and lead_frames_for(1) == 3  # bursts of 4 and more need none
    damaged = dataclasses.replace(burst, images=burst.images[:1], timestamps_ms=burst.timestamps_ms[:1],
                                  frame_numbers=burst.frame_numbers[:1])
    with pytest.raises(RecordingError, match=r"x\.bag: the file says 3 lead frames"):
        burst_of(Path("x.bag"), damaged, 3)

"""``booth synth``: virtual-booth recordings that pyrealsense2 plays back as rendered, with ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cameras.booth_config import load_booth_config
from cameras.errors import RecordingError, ScenarioError
from cameras.playback import read_recording
from cameras.recording_set import load_ground_truth, open_recording_set
from cameras.synth import synthesize
from cameras.virtual_booth import build_booth, load_scenario, render_recording
from service.cli import main

TINY = """base = "quick"
name = "tiny"
frames_per_position = 2
[cube]
heights_m = [1.50]
captures_per_height = 1
"""


@pytest.fixture
def tiny_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY, encoding="utf-8")
    return path


@pytest.mark.parametrize("fmt", ["bag", "db3"])
def test_synth_writes_recordings_that_play_back_as_rendered(tmp_path: Path, tiny_scenario: Path, fmt: str) -> None:
    out = tmp_path / "set"
    summary = synthesize(out, scenario=str(tiny_scenario), seed=7, recording_format=fmt)

    recording_set = open_recording_set(out)
    assert summary.recordings == 12 and recording_set.recording_count == 12
    assert list(recording_set.positions) == ["h01-c1"]
    booth = build_booth(load_scenario(tiny_scenario), 7)
    serial = booth.rows[1][2]
    path = recording_set.positions["h01-c1"][serial]
    assert path.suffix == f".{fmt}"
    task_index = [s for row in booth.rows for s in row].index(serial)  # tasks run position by position
    expected = render_recording(booth, serial, "h01-c1", np.random.default_rng([7, task_index]))

    played = read_recording(path)

    assert played.serial == serial
    assert len(played.depth.images) == len(played.color.images) == 2
    for got, want in zip(
        played.depth.images + played.color.images, expected.depth.images + expected.color.images, strict=True
    ):
        np.testing.assert_array_equal(got, want)
    assert played.depth_intrinsics.fx == pytest.approx(expected.depth_intrinsics.fx, rel=1e-6)
    assert played.color_intrinsics.ppy == pytest.approx(expected.color_intrinsics.ppy, rel=1e-6)
    assert played.color_intrinsics.model is expected.color_intrinsics.model
    assert played.depth_scale == pytest.approx(0.001, rel=1e-6)
    np.testing.assert_allclose(played.color_from_depth, expected.color_from_depth, atol=1e-6)


def test_synth_writes_booth_config_and_consistent_ground_truth(tmp_path: Path, tiny_scenario: Path) -> None:
    out = tmp_path / "set"
    synthesize(out, scenario=str(tiny_scenario), seed=3)

    booth = load_booth_config(out / "booth.toml")
    truth = load_ground_truth(out)
    assert len(booth.rows) == 3 and all(len(row) == 4 for row in booth.rows)
    assert truth.reference_camera == booth.reference == booth.rows[0][0]
    np.testing.assert_allclose(truth.T_reference_from_camera[booth.reference], np.eye(4), atol=1e-12)
    raw = json.loads((out / "ground_truth.json").read_text())
    world_from = {s: np.asarray(m) for s, m in raw["T_world_from_camera"].items()}
    reference_from_world = np.linalg.inv(world_from[booth.reference])
    for serial, matrix in truth.T_reference_from_camera.items():
        np.testing.assert_allclose(matrix, reference_from_world @ world_from[serial], atol=1e-9)


def test_unknown_scenario_is_named_with_the_available_ones(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="nosuch") as error:
        synthesize(tmp_path / "out", scenario="nosuch")
    assert "standard" in str(error.value) and not (tmp_path / "out").exists()


def test_invalid_field_is_named(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "quick"\n[depth]\nwidth = -5\n', encoding="utf-8")
    assert main(["synth", str(tmp_path / "out"), "--scenario", str(bad)]) == 1
    assert "depth.width" in capsys.readouterr().err


def test_output_folder_that_is_not_empty_is_refused_and_kept(tmp_path: Path, tiny_scenario: Path) -> None:
    out = tmp_path / "set"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(RecordingError, match="not empty"):
        synthesize(out, scenario=str(tiny_scenario))
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep me"

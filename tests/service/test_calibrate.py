"""``booth calibrate`` end to end on a virtual booth: accuracy against ground truth, report, exports."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from calibration.metrics import ground_truth_errors
from cameras.bag_writer import write_bag
from cameras.playback import read_recording
from cameras.recording_set import load_ground_truth
from service.cli import main
from service.extrinsics_document import load_extrinsics
from tests.service.test_api import quick_recordings

# the paper-method baseline bounds (issue 3) on the quick booth
MAX_ROTATION_DEG = 1.0
MAX_TRANSLATION_MM = 15.0


@pytest.fixture(scope="module")
def quick_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)  # seed 11, rendered once per session (read only here)


@pytest.fixture(scope="module")
def calibrated(quick_set: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("calibrated")
    out, report = folder / "extrinsics.json", folder / "report"
    assert main(["calibrate", str(quick_set), "--out", str(out), "--report", str(report), "--method", "paper"]) == 0
    return out, report


def test_every_camera_is_calibrated_within_the_baseline_bounds(quick_set: Path, calibrated: tuple[Path, Path]) -> None:
    document = load_extrinsics(calibrated[0])
    truth = load_ground_truth(quick_set)

    errors = ground_truth_errors(document.transforms(), truth.T_reference_from_camera, document.reference_camera)

    assert document.method == "paper" and len(document.cameras) == 12
    assert errors.max_rotation_deg <= MAX_ROTATION_DEG, errors
    assert errors.max_translation_mm <= MAX_TRANSLATION_MM, errors
    np.testing.assert_allclose(document.camera(document.reference_camera).matrix, np.eye(4), atol=1e-12)
    assert set(document.metrics) == {"per_row", "inter_row", "total"}
    assert set(document.metrics["inter_row"]) == {"Row 2-1", "Row 3-2"}
    assert document.metrics["total"]["position_error_mm"] < MAX_TRANSLATION_MM


def test_report_has_the_tables_and_the_pose_plot(calibrated: tuple[Path, Path]) -> None:
    report = (calibrated[1] / "report.md").read_text()
    for heading in ("## Cameras", "Table 1", "Row 3-2", "## Observations left out", "## Camera poses", "## Time"):
        assert heading in report
    assert "error vs truth deg" in report
    png = calibrated[1] / "camera_poses.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_calibmarker_export_holds_every_matrix_row_major(calibrated: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "calibrationFile.cfg"
    assert main(["export", str(calibrated[0]), "--format", "calibmarker", "--out", str(out)]) == 0
    document = load_extrinsics(calibrated[0])
    entries = dict(line.split("=", 1) for line in out.read_text().splitlines())
    assert entries["numCams"] == "12"
    for index, camera in enumerate(document.cameras):
        assert entries[f"idCam:{index}"] == camera.serial
        values = np.array([float(v) for v in entries[f"matCam:{index}"].split(",")])
        np.testing.assert_allclose(values.reshape(4, 4), camera.matrix, atol=1e-8)


def test_merged_ply_and_compare(
    quick_set: Path, calibrated: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # two of the set's positions: every camera's cube at each, a fifth of the reading
    recordings = tmp_path / "two-positions"
    recordings.mkdir()
    shutil.copy2(quick_set / "booth.toml", recordings / "booth.toml")
    for position in sorted(p for p in quick_set.iterdir() if p.is_dir())[:2]:
        shutil.copytree(position, recordings / position.name)
    ply = tmp_path / "cube.ply"
    assert (
        main(["export", str(calibrated[0]), "--format", "ply", "--recordings", str(recordings), "--out", str(ply)]) == 0
    )
    cloud = o3d.io.read_point_cloud(str(ply))
    assert len(cloud.points) > 1000 and cloud.has_colors()
    # the merged cube spans about one edge (0.25 m) plus noise, not a smear across the booth
    extent = np.asarray(cloud.points).max(axis=0) - np.asarray(cloud.points).min(axis=0)
    assert np.all(extent < 2.5)

    shifted = json.loads(calibrated[0].read_text())
    for camera in shifted["cameras"]:
        camera["T_reference_from_camera"][0][3] += 0.01
    other = tmp_path / "shifted.json"
    other.write_text(json.dumps(shifted))
    capsys.readouterr()
    assert main(["compare", str(calibrated[0]), str(other), str(recordings)]) == 0
    text = capsys.readouterr().out
    assert "Hausdorff 10.00 mm" in text and "Wasserstein 10.00 mm" in text
    assert "10.00" in text.splitlines()[1]


def test_bad_input_names_each_uncalibrated_camera(
    quick_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(quick_set, broken)
    no_colour, vanished = "213622070203", "213622070304"
    for path in broken.glob(f"*/{no_colour}.bag"):
        recording = read_recording(path)
        path.unlink()
        write_bag(path, replace(recording, color=None, color_intrinsics=None))
    for path in broken.glob(f"*/{vanished}.bag"):
        path.unlink()
    out = tmp_path / "extrinsics.json"

    assert main(["calibrate", str(broken), "--out", str(out)]) == 0

    document = load_extrinsics(out)
    reasons = {entry["serial"]: entry["reason"] for entry in document.model_extra["uncalibrated"]}
    assert set(reasons) == {no_colour, vanished}
    assert "no colour stream" in reasons[no_colour]
    assert len(document.cameras) == 10
    printed = capsys.readouterr().out
    assert no_colour in printed and vanished in printed


def test_nothing_usable_exits_non_zero_and_keeps_the_existing_file(
    quick_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    one_position = tmp_path / "one"
    one_position.mkdir()
    shutil.copy(quick_set / "booth.toml", one_position)
    shutil.copytree(quick_set / "h01-c1", one_position / "h01-c1")
    out = tmp_path / "extrinsics.json"

    assert main(["calibrate", str(one_position), "--out", str(out)]) == 1
    assert "not calibrated" in capsys.readouterr().out

    out.write_text("precious")
    assert main(["calibrate", str(one_position), "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_text() == "precious"


def test_missing_or_malformed_recording_set_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["calibrate", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.json")]) == 1
    assert "nowhere" in capsys.readouterr().err
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "booth.toml").write_text("[[rows]]\ncameras = []\n")
    assert main(["calibrate", str(tmp_path / "set"), "--out", str(tmp_path / "x.json")]) == 1
    assert "rows" in capsys.readouterr().err


def test_tune_ranks_every_grid_point_by_table1_error(
    quick_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(
        "[faces]\nmax_normal_deviation_deg = [20.0]\n[graph]\nmin_inliers = [3, 99]\n"
        "distance_threshold_mm = [10.0, 20.0]\n"
    )

    assert main(["tune", str(quick_set), "--grid", str(grid)]) == 0

    lines = capsys.readouterr().out.strip().splitlines()
    assert "MAE mm" in lines[0] and "truth max deg" in lines[0]
    rows = [line.split() for line in lines[1:]]
    assert len(rows) == 4
    losses = [float(row[-3]) for row in rows]
    assert losses == sorted(losses)
    # demanding 99 shared positions per camera pair calibrates nothing beyond the reference: ranked last
    assert [row[2] for row in rows[2:]] == ["99", "99"] and [row[4] for row in rows[:2]] == ["12", "12"]


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[facez]\nx = [1]\n", "[facez]: unknown section"),
        ("[faces]\nnope = [1]\n", "faces.nope: unknown parameter"),
        ("[graph]\nalpha = []\n", "graph.alpha: needs at least one value"),
        ("", "names no parameter"),
    ],
)
def test_bad_grid_file_is_named(
    quick_set: Path, tmp_path: Path, capsys: pytest.CaptureFixture, text: str, named: str
) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(text)
    assert main(["tune", str(quick_set), "--grid", str(grid)]) == 1
    assert named in capsys.readouterr().err


def test_booth_frame_export_needs_a_document_that_has_one(
    calibrated: tuple[Path, Path], capsys: pytest.CaptureFixture
) -> None:
    out = calibrated[0]
    stored = json.loads(out.read_text())
    assert "booth_frame" not in stored and not any("T_booth_from_camera" in c for c in stored["cameras"])

    assert main(["export", str(out), "--format", "calibmarker", "--frame", "booth"]) == 1
    error = capsys.readouterr().err
    assert str(out) in error and "--frame booth" in error

"""The global method (the default) end to end on the quick virtual booth: accuracy, document, report, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration.metrics import ground_truth_errors
from calibration.result import RejectedPlane
from calibration.uncertainty import UNCHECKED, VERDICTS
from cameras.recording_set import load_ground_truth
from service.cli import main
from service.extrinsics_document import document_from_result, load_extrinsics
from service.pipeline import DEFAULT_METHOD, CalibrationRun, run_calibration
from service.report import write_report
from tests.service.test_api import quick_recordings

# Quick booth (8 positions, 424x240, one frame): the paper's method ends near 0.23 deg / 5.5 mm,
# the global method near 0.11 deg / 2.5 mm; the bounds leave room for noise, not for regressions.
MAX_ROTATION_DEG = 0.15
MAX_TRANSLATION_MM = 3.5
PAPER_RATIO = 0.6  # "clearly better": at most this fraction of the paper's worst camera
SCALE_TOLERANCE = 0.003  # the quick booth's 8 positions pin each scale to ~0.1-0.2 %
# Booth frame on the quick booth: its floor is seen by the top row only, each camera within ~1 mm /
# 0.05 deg of the truth and its scale within 0.05 %; the floor fit lands within ~1-2 mm and ~0.03 deg.
MAX_UP_ERROR_DEG = 0.1
MAX_HEIGHT_ERROR_MM = 4.0


@pytest.fixture(scope="module")
def quick_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)  # seed 11, rendered once per session (read only here)


@pytest.fixture(scope="module")
def run(quick_set: Path) -> CalibrationRun:
    return run_calibration(quick_set)


def test_global_is_the_default_and_clearly_better_than_the_paper(quick_set: Path, run: CalibrationRun) -> None:
    truth = load_ground_truth(quick_set)
    assert DEFAULT_METHOD == "global" and run.method == "global" and run.initial is not None
    errors = ground_truth_errors(run.result.transforms, truth.T_reference_from_camera, run.result.reference_camera)
    paper = ground_truth_errors(run.initial.transforms, truth.T_reference_from_camera, run.initial.reference_camera)

    assert len(run.result.cameras) == 12 and not errors.missing
    assert errors.max_rotation_deg <= MAX_ROTATION_DEG, errors
    assert errors.max_translation_mm <= MAX_TRANSLATION_MM, errors
    assert errors.max_rotation_deg <= PAPER_RATIO * paper.max_rotation_deg, (errors, paper)
    assert errors.max_translation_mm <= PAPER_RATIO * paper.max_translation_mm, (errors, paper)
    assert run.result.metrics.total.position_error_mm < run.initial.metrics.total.position_error_mm
    assert {"read_and_features", "graph_calibration", "global_refinement", "holdout"} <= set(run.stage_times_s)


def test_document_carries_depth_correction_uncertainty_and_verdicts(
    quick_set: Path, run: CalibrationRun, tmp_path: Path
) -> None:
    path = tmp_path / "extrinsics.json"
    path.write_text(json.dumps(document_from_result(run.result, {"session": "quick"}).model_dump(mode="json")))
    document = load_extrinsics(path)
    truth = json.loads((quick_set / "ground_truth.json").read_text())["depth_scale_true"]

    assert document.method == "global"
    for camera in document.cameras:
        assert abs(camera.depth_scale / truth[camera.serial] - 1) < SCALE_TOLERANCE, camera.serial
        correction = camera.depth_correction
        assert correction is not None and correction["model"] in ("cosine", "scale")
        assert correction["scale"] == pytest.approx(camera.depth_scale)  # booth.toml sets no factor here
        assert len(correction["coeffs"]) == len(correction["terms"])
        assert camera.verdict in VERDICTS and camera.verdict_reason
        assert camera.heldout_mm is not None and camera.heldout_deg is not None
        assert camera.uncertainty_deg is not None and camera.uncertainty_mm is not None
        if camera.serial != document.reference_camera:
            assert camera.uncertainty_deg > 0 and camera.uncertainty_mm > 0


def test_report_shows_scale_field_uncertainty_verdict_and_heldout(
    quick_set: Path, run: CalibrationRun, tmp_path: Path
) -> None:
    report = write_report(run, tmp_path / "report", load_ground_truth(quick_set)).read_text()
    for text in (
        "field RMS %",
        "1-sigma deg",
        "held-out mm",
        "verdict",
        "## Verdicts (held-out positions)",
        "The paper's graph solution it started from",
        "| global_refinement |",
        "| holdout |",
    ):
        assert text in report, text


def test_report_lists_the_scene_planes_left_out(run: CalibrationRun, tmp_path: Path) -> None:
    assert run.result.scene_planes and not run.result.rejected_planes  # the quick booth's walls are flat
    reason = "not flat: its points scatter 3.1x the stereo noise expected at 1.9 m (at most 2.5x)"
    curtain = RejectedPlane(np.array([0.0, 1.0, 0.0]), -0.85, ("213622070102", "213622070103"), 16, reason)
    curtained = replace(run, result=replace(run.result, rejected_planes=(curtain,)))
    report = write_report(curtained, tmp_path / "report").read_text()
    section = report.split("## Scene planes (floor, walls) in the global solve")[1].split("\n## ")[0]
    assert "| +0.000 +1.000 +0.000 | -850.0 | 213622070102, 213622070103 | 16 | " + reason + " |" in section
    assert section.count("\n| ") == 2 + len(run.result.scene_planes) + 2 + 1  # two tables: headers, rows


def test_cli_switches_method_and_depth_self_calibration(quick_set: Path, tmp_path: Path) -> None:
    rigid, paper = tmp_path / "rigid.json", tmp_path / "paper.json"
    assert main(["calibrate", str(quick_set), "--out", str(rigid), "--no-depth-self-calibration"]) == 0
    assert main(["calibrate", str(quick_set), "--out", str(paper), "--method", "paper"]) == 0

    rigid_document, paper_document = load_extrinsics(rigid), load_extrinsics(paper)
    assert rigid_document.method == "global" and paper_document.method == "paper"
    assert all(
        c.depth_correction is not None and c.depth_correction["model"] == "scale" for c in rigid_document.cameras
    )
    assert all(c.depth_correction is None and c.verdict == UNCHECKED for c in paper_document.cameras)


def test_cli_booth_frame_puts_every_camera_at_its_true_height(quick_set: Path, tmp_path: Path) -> None:
    out, report, exported = tmp_path / "booth.json", tmp_path / "report", tmp_path / "booth.cfg"
    assert main(["calibrate", str(quick_set), "--out", str(out), "--frame", "booth", "--report", str(report)]) == 0
    document = load_extrinsics(out)
    world_from_camera = json.loads((quick_set / "ground_truth.json").read_text())["T_world_from_camera"]
    frame = document.booth_frame

    assert frame is not None and frame.cameras and 0 < frame.floor_rms_mm < 10
    reference_from_booth = np.linalg.inv(frame.matrix)
    up = np.asarray(world_from_camera[document.reference_camera])[:3, :3].T @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(min(1.0, up @ reference_from_booth[:3, 2]))) < MAX_UP_ERROR_DEG
    for camera in document.cameras:
        booth_from_camera = np.asarray(camera.T_booth_from_camera)
        np.testing.assert_allclose(booth_from_camera, frame.matrix @ camera.matrix, atol=1e-9)
        height_error_mm = (booth_from_camera[2, 3] - world_from_camera[camera.serial][2][3]) * 1000
        assert abs(height_error_mm) < MAX_HEIGHT_ERROR_MM, (camera.serial, height_error_mm)
    assert "## Booth frame (floor fit)" in (report / "report.md").read_text()
    assert "## Scene planes (floor, walls) in the global solve" in (report / "report.md").read_text()

    assert main(["export", str(out), "--format", "calibmarker", "--frame", "booth", "--out", str(exported)]) == 0
    entries = dict(line.split("=", 1) for line in exported.read_text().splitlines())
    for index, camera in enumerate(document.cameras):
        values = np.array([float(v) for v in entries[f"matCam:{index}"].split(",")]).reshape(4, 4)
        np.testing.assert_allclose(values, np.asarray(camera.T_booth_from_camera), atol=1e-8)

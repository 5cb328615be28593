"""Issue 3's bounds for the paper's method on the standard virtual booth (run: pytest bench -m bench -s)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from bench.conftest import RESULTS, record
from calibration.metrics import ground_truth_errors
from cameras.recording_set import load_ground_truth
from service.pipeline import run_calibration

pytestmark = pytest.mark.bench

SYNTH_BUDGET_S = 120.0
CALIBRATION_BUDGET_S = 60.0
FACE_EXTRACTION_BUDGET_S = 0.150
MAX_ROTATION_DEG = 1.0
MAX_TRANSLATION_MM = 15.0


def test_standard_set_renders_in_budget(standard_set: Path) -> None:
    elapsed = json.loads((RESULTS / "synth_standard.json").read_text())["elapsed_s"]
    assert elapsed <= SYNTH_BUDGET_S


def test_paper_method_on_standard(standard_set: Path) -> None:
    started = time.perf_counter()
    run = run_calibration(standard_set, "paper", workers=2)
    elapsed = time.perf_counter() - started
    truth = load_ground_truth(standard_set)
    errors = ground_truth_errors(run.result.transforms, truth.T_reference_from_camera, run.result.reference_camera)
    stages = run.feature_stage_means_s()
    face_times = sorted(o.timings_s.get("faces", 0.0) for o in run.outcomes)
    total = run.result.metrics.total
    record(
        "paper_standard",
        {
            "cameras_calibrated": len(run.result.cameras),
            "max_rotation_deg": round(errors.max_rotation_deg, 3),
            "max_translation_mm": round(errors.max_translation_mm, 2),
            "mean_rotation_deg": round(errors.mean_rotation_deg, 3),
            "mean_translation_mm": round(errors.mean_translation_mm, 2),
            "table1_total_mm": total.position_error_mm,
            "table1_total_deg": total.angle_error_deg,
            "elapsed_s": round(elapsed, 1),
            "stage_s": {k: round(v, 2) for k, v in run.stage_times_s.items()},
            "per_observation_mean_s": {k: round(v, 4) for k, v in stages.items()},
            "face_extraction_p95_s": round(face_times[int(0.95 * (len(face_times) - 1))], 4),
            "rejected": len(run.rejected),
        },
    )
    assert len(run.result.cameras) == 12, run.result.uncalibrated
    assert errors.max_rotation_deg <= MAX_ROTATION_DEG
    assert errors.max_translation_mm <= MAX_TRANSLATION_MM
    assert stages["faces"] <= FACE_EXTRACTION_BUDGET_S
    assert elapsed <= CALIBRATION_BUDGET_S

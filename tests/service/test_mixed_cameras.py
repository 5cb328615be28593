"""A recording set may mix cameras of different resolutions and colour models (issue 4)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from calibration.metrics import ground_truth_errors
from cameras.recording_set import load_ground_truth
from cameras.synth import synthesize
from service.cli import main
from service.extrinsics_document import load_extrinsics

# same booth geometry as `quick` for a seed, at other resolutions and without colour distortion
HIRES = """base = "quick"
name = "quick-hires"
[depth]
width = 848
height = 480
[color]
width = 640
height = 360
distortion = "none"
"""
SEED = 5
MAX_ROTATION_DEG = 1.0  # the paper method's bounds; each camera must be at least that good
MAX_TRANSLATION_MM = 15.0


def test_set_mixing_resolutions_and_models_calibrates_every_camera(tmp_path: Path) -> None:
    scenario = tmp_path / "hires.toml"
    scenario.write_text(HIRES, encoding="utf-8")
    low, high = tmp_path / "low", tmp_path / "high"
    synthesize(low, scenario="quick", seed=SEED)
    synthesize(high, scenario=str(scenario), seed=SEED, recording_format="db3")
    mixed_serials = {"213622070102", "213622070204", "213622070301", "213622070303"}
    for serial in mixed_serials:  # these cameras are 848x480 .db3 with undistorted colour
        for path in low.glob(f"*/{serial}.bag"):
            path.unlink()
            shutil.copy(high / path.parent.name / f"{serial}.db3", path.parent)
    out = tmp_path / "extrinsics.json"

    assert main(["calibrate", str(low), "--out", str(out), "--method", "paper"]) == 0

    document = load_extrinsics(out)
    truth = load_ground_truth(low)
    errors = ground_truth_errors(document.transforms(), truth.T_reference_from_camera, document.reference_camera)
    assert len(document.cameras) == 12
    assert errors.max_rotation_deg <= MAX_ROTATION_DEG and errors.max_translation_mm <= MAX_TRANSLATION_MM
    for serial in mixed_serials:
        assert errors.camera(serial).translation_mm <= MAX_TRANSLATION_MM


@pytest.mark.parametrize("serial", ["213622070102"])
def test_recording_set_rejects_two_files_for_one_camera(tmp_path: Path, serial: str) -> None:
    from cameras.errors import RecordingError  # noqa: PLC0415
    from cameras.recording_set import open_recording_set  # noqa: PLC0415

    (tmp_path / "h01-c1").mkdir()
    (tmp_path / "booth.toml").write_text(f'[[rows]]\ncameras = ["{serial}"]\n')
    (tmp_path / "h01-c1" / f"{serial}.bag").write_bytes(b"x")
    (tmp_path / "h01-c1" / f"{serial}.db3").write_bytes(b"x")
    with pytest.raises(RecordingError, match=f"camera {serial} has both"):
        open_recording_set(tmp_path)

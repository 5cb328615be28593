"""Partial views end to end on a rendered booth whose middle row is level with a band of cube heights
(the virtual booth's ``partial_views`` layout at quick size): every camera calibrated within the
issue's target, and the nightly check measures every camera on a parked cube the middle row sees
with two faces, and finds and re-locates a bumped one there."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.drift import moved_cameras, relocate
from calibration.features import observe_cube
from calibration.metrics import ground_truth_errors
from calibration.observation import CubeObservation
from calibration.transforms import make_transform, rotation_angle_deg, translation_distance_m
from cameras.recording_set import load_ground_truth
from cameras.synth import booth_config_for, synthesize
from cameras.virtual_booth import VirtualBooth, build_booth, load_scenario, render_recording
from service.extrinsics_document import ExtrinsicsDocument, document_from_result
from service.nightly import calibration_sigma, corrected, measure_drift
from service.pipeline import CalibrationRun, booth_feature_params, run_calibration

SEED = 5  # a test seed: nothing was tuned on it
# partial_views at the robustness bench's quick size, one capture per height (6 positions).
SCENARIO = {
    "base": "partial_views",
    "name": "partial_views-test",
    "frames_per_position": 1,
    "depth": {"width": 424, "height": 240},
    "color": {"width": 424, "height": 240},
    "noise": {"hole_blob_px": 5.0},
    "cube": {"captures_per_height": 1},
}
TARGET_DEG, TARGET_MM = 0.10, 1.5  # issue 15, standard-like booths: the median camera must meet it
# Six positions pin each camera to about 0.6-1.0 mm (1 sigma, the calibration's own figure), so the worst
# of 12 lands between 0.7 and 2.3 mm depending on a few pixels of segmentation (measured 0.037 deg /
# 0.72 mm and 0.108 deg / 2.31 mm with two segmentation versions): bound it 1.5x the worse, and hold
# every camera to its own stated uncertainty.
WORST_DEG, WORST_MM = 0.16, 3.5
SIGMAS = 3.0
LEVEL = "h05-c1"  # the band level with the middle row: it sees two side faces there
MIDDLE_ROW = 1
BUMP_MM, BUMP_DEG = 3.0, 0.3
THRESHOLD_MM, THRESHOLD_DEG = 1.0, 0.1  # below the service's defaults: what the uncertainty allows


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("partial-views") / "partial_views-test.json"
    path.write_text(json.dumps(SCENARIO), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def booth(scenario_file: Path) -> VirtualBooth:
    return build_booth(load_scenario(scenario_file), SEED)


@pytest.fixture(scope="module")
def run(scenario_file: Path, tmp_path_factory: pytest.TempPathFactory) -> CalibrationRun:
    out = tmp_path_factory.mktemp("partial-views-set") / "recordings"
    synthesize(out, scenario=str(scenario_file), seed=SEED)
    return run_calibration(out)


def test_the_middle_row_sees_two_faces_at_most_positions(run: CalibrationRun, booth: VirtualBooth) -> None:
    middle = [o for o in run.observations if o.serial in booth.rows[MIDDLE_ROW]]
    assert sum(not o.complete for o in middle) > len(middle) / 2
    assert all(len(o.faces) == 2 for o in middle if o.position == LEVEL)


def test_every_camera_is_calibrated_within_its_stated_uncertainty(run: CalibrationRun) -> None:
    truth = load_ground_truth(run.recordings.root)
    errors = ground_truth_errors(run.result.transforms, truth.T_reference_from_camera, run.result.reference_camera)
    assert not run.result.uncalibrated and not errors.missing
    assert errors.max_rotation_deg <= WORST_DEG and errors.max_translation_mm <= WORST_MM, errors
    others = [c for c in errors.cameras if c.serial != run.result.reference_camera]
    assert np.median([c.rotation_deg for c in others]) <= TARGET_DEG, errors
    assert np.median([c.translation_mm for c in others]) <= TARGET_MM, errors
    stated = {c.serial: c for c in run.result.cameras}
    for error in others:
        camera = stated[error.serial]
        assert camera.uncertainty_mm is not None and camera.uncertainty_deg is not None
        assert error.translation_mm <= SIGMAS * camera.uncertainty_mm, (error, camera.uncertainty_mm)
        assert error.rotation_deg <= SIGMAS * camera.uncertainty_deg, (error, camera.uncertainty_deg)


def parked_capture(booth: VirtualBooth, night: int, moved: VirtualBooth | None = None) -> list[CubeObservation]:
    """Every camera's view of the cube parked at ``LEVEL`` on one night (fresh noise), rendered and
    extracted as the service would; ``moved``: the booth after a knock, for the cameras it moved."""
    params = booth_feature_params(booth_config_for(booth))
    observations = []
    for index, camera in enumerate(booth.cameras):
        scene = moved if moved is not None else booth
        recording = render_recording(scene, camera.serial, LEVEL, np.random.default_rng([SEED, index, night]))
        result = observe_cube(recording.frames(), f"night-{night}", params=params)
        if isinstance(result, CubeObservation):
            observations.append(result)
    return observations


@pytest.fixture(scope="module")
def document(run: CalibrationRun) -> ExtrinsicsDocument:
    return document_from_result(run.result, {"session": "test"})


def test_a_quiet_night_checks_every_camera_with_its_uncertainty(
    booth: VirtualBooth, document: ExtrinsicsDocument, run: CalibrationRun
) -> None:
    parked = corrected(parked_capture(booth, 1), document, run.depth_intrinsics)
    drift = measure_drift(parked, document, [c.serial for c in booth.cameras])
    assert all(d.measured for d in drift.values()), {s: d.note for s, d in drift.items()}
    assert {drift[s].faces for s in booth.rows[MIDDLE_ROW]} == {2}
    assert not moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG)
    for camera in drift.values():  # the apparent drift is what the uncertainty says
        assert camera.mm < 4 * camera.sigma_mm and camera.deg < 4 * camera.sigma_deg


def test_a_knocked_middle_row_camera_is_found_and_put_back(
    booth: VirtualBooth, document: ExtrinsicsDocument, run: CalibrationRun
) -> None:
    serial = booth.rows[MIDDLE_ROW][1]
    knock = make_transform(Rotation.from_rotvec([0.0, np.radians(BUMP_DEG), 0.0]), [BUMP_MM / 1000, 0.0, 0.0])
    moved = booth.with_camera_moved(serial, knock)
    parked = corrected(parked_capture(booth, 2, moved), document, run.depth_intrinsics)
    serials = [c.serial for c in booth.cameras]
    drift = measure_drift(parked, document, serials)
    assert moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG) == [serial]
    transforms = document.transforms()
    pose = relocate(serial, parked, transforms, [s for s in serials if s != serial], calibration_sigma(document))
    truth = moved.reference_from_camera(serial)
    before = rotation_angle_deg(transforms[serial], truth), translation_distance_m(transforms[serial], truth)
    after = rotation_angle_deg(pose, truth), translation_distance_m(pose, truth)
    assert after[0] < before[0] / 2 and after[1] < before[1] / 2

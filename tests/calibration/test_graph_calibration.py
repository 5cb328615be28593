"""The paper's graph calibration on the seeded synthetic 3x4 booth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration.cube_symmetry import cube_rotations
from calibration.errors import CalibrationError
from calibration.graph_calibration import GraphParams, calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.observation import RejectedObservation
from calibration.result import CalibrationResult
from calibration.transforms import invert_transform, rotation_angle_deg, translation_distance_m
from tests.calibration.synthetic import SyntheticBooth, make_booth, perturb_cube

MAX_ROTATION_DEG = 0.2
MAX_TRANSLATION_MM = 2.0
OUTLIER_ANGLE_DEG = 10.0
OUTLIER_SHIFT_M = 0.05


def assert_accurate(result: CalibrationResult, booth: SyntheticBooth, serials: list[str] | None = None) -> None:
    errors = ground_truth_errors(
        result.transforms, booth.truth if serials is None else {s: booth.truth[s] for s in serials}
    )
    assert not errors.missing
    assert errors.max_rotation_deg < MAX_ROTATION_DEG
    assert errors.max_translation_mm < MAX_TRANSLATION_MM


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_every_camera(seed: int) -> None:
    booth = make_booth(seed)
    result = calibrate_paper(booth.observations, booth.rows)  # its speed: bench/test_graph_speed.py
    assert result.method == "paper"
    assert result.reference_camera == booth.reference
    assert not result.uncalibrated
    assert not result.outliers
    assert_accurate(result, booth)
    assert np.array_equal(result.camera(booth.reference).T_reference_from_camera, np.eye(4))


def test_reports_what_the_extrinsics_document_needs() -> None:
    booth = make_booth(0)
    scale = {booth.rows[1][2]: 0.995}
    result = calibrate_paper(booth.observations, booth.rows, depth_scale=scale)
    assert [c.serial for c in result.cameras] == [s for row in booth.rows for s in row]
    for camera in result.cameras:
        assert (camera.row, camera.col) == next(
            (i, j) for i, row in enumerate(booth.rows, 1) for j, s in enumerate(row, 1) if s == camera.serial
        )
        assert camera.depth_scale == scale.get(camera.serial, 1.0)
        assert camera.residual_mm is not None and 0 < camera.residual_mm < 1.0
        assert camera.residual_deg is not None and 0 < camera.residual_deg < 0.2
        assert camera.observations == len(camera.positions) >= 3
    assert result.positions == tuple(sorted(booth.world_from_cube))
    assert {link.stage for link in result.links} == {"intra_row", "inter_row"}
    assert result.row_references == tuple(row[0] for row in booth.rows)
    assert result.metrics.total.position_error_mm is not None


def test_inter_row_links_chain_row_to_row() -> None:
    booth = make_booth(0)
    result = calibrate_paper(booth.observations, booth.rows)
    inter = [link for link in result.links if link.stage == "inter_row"]
    rows = [(booth.row_of(link.parent), booth.row_of(link.child)) for link in inter]
    assert rows == [(1, 2), (2, 3)]


def test_resolved_symmetries_give_one_cube_pose_per_position() -> None:
    booth = make_booth(0)
    result = calibrate_paper(booth.observations, booth.rows)
    poses = {pose.position: pose for pose in result.cube_poses}
    assert len(result.symmetries) == len(booth.observations)
    for observation in booth.observations:
        index = result.symmetry_index(observation.serial, observation.position)
        cube = result.camera(observation.serial).T_reference_from_camera @ observation.camera_from_cube
        cube[:3, :3] = cube[:3, :3] @ cube_rotations()[index]
        mean = poses[observation.position].T_reference_from_cube
        assert rotation_angle_deg(mean, cube) < 0.5
        assert translation_distance_m(mean, cube) < 0.002
    # And the mean cube is where the truth put it, up to the cube's symmetry.
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    for position, pose in poses.items():
        true_centre = (reference_from_world @ booth.world_from_cube[position])[:3, 3]
        assert np.linalg.norm(pose.T_reference_from_cube[:3, 3] - true_centre) < 0.002


def test_ransac_flags_injected_outliers_and_stays_accurate() -> None:
    booth = make_booth(0)
    rng = np.random.default_rng(11)
    targets = {(booth.rows[0][1], "p02"), (booth.rows[1][2], "p05"), (booth.rows[2][2], "p08")}
    observations = [
        perturb_cube(o, OUTLIER_ANGLE_DEG, OUTLIER_SHIFT_M, rng) if (o.serial, o.position) in targets else o
        for o in booth.observations
    ]
    assert sum((o.serial, o.position) in targets for o in observations) == len(targets)
    result = calibrate_paper(observations, booth.rows)
    assert {(o.serial, o.position) for o in result.outliers} == targets
    for outlier in result.outliers:
        assert outlier.angle_deg > 5.0
        assert "RANSAC" in outlier.reason
        assert outlier.position not in result.camera(outlier.serial).positions
    assert_accurate(result, booth)


def test_camera_without_observations_is_uncalibrated() -> None:
    booth = make_booth(0)
    silent = booth.rows[1][3]
    result = calibrate_paper(booth.without(lambda o: o.serial == silent).observations, booth.rows)
    assert [(u.serial, u.row, u.col) for u in result.uncalibrated] == [(silent, 2, 4)]
    assert "no valid observation" in result.uncalibrated[0].reason
    assert_accurate(result, booth, [s for row in booth.rows for s in row if s != silent])


def test_row_that_cannot_be_linked_is_uncalibrated() -> None:
    booth = make_booth(0)
    # Row 3 captured on its own: no capture in which it and another row saw the cube together.
    observations = [
        replace(o, position=f"{o.position}-alone") if booth.row_of(o.serial) == 3 else o for o in booth.observations
    ]
    result = calibrate_paper(observations, booth.rows)
    unlinked = {u.serial: u.reason for u in result.uncalibrated}
    assert set(unlinked) == set(booth.rows[2])
    assert all("row 3 shares no consistent cube positions" in reason for reason in unlinked.values())
    assert result.row_references[2] == booth.rows[2][0]  # the row itself was solved
    assert_accurate(result, booth, [*booth.rows[0], *booth.rows[1]])


def test_given_reference_in_another_row() -> None:
    booth = make_booth(1)
    reference = booth.rows[1][2]
    result = calibrate_paper(booth.observations, booth.rows, reference=reference)
    assert result.reference_camera == reference
    assert result.row_references[1] == reference
    errors = ground_truth_errors(result.transforms, booth.truth, reference=reference)
    assert errors.max_rotation_deg < MAX_ROTATION_DEG
    assert errors.max_translation_mm < MAX_TRANSLATION_MM
    assert np.array_equal(result.camera(reference).T_reference_from_camera, np.eye(4))


def test_reference_without_observations_leaves_everything_uncalibrated() -> None:
    booth = make_booth(0)
    result = calibrate_paper(booth.without(lambda o: o.serial == booth.reference).observations, booth.rows)
    assert not result.cameras
    reasons = {u.serial: u.reason for u in result.uncalibrated}
    assert reasons[booth.reference] == "no valid observation: it recorded no position"
    assert all(booth.reference in reason for serial, reason in reasons.items() if serial != booth.reference)


def test_cube_turned_about_one_axis_is_reported_not_guessed() -> None:
    booth = make_booth(0, centred=True)
    result = calibrate_paper(booth.observations, booth.rows)
    assert [c.serial for c in result.cameras] == [booth.reference]
    assert any("symmetries apart" in u.reason for u in result.uncalibrated)


def test_malformed_and_foreign_observations_are_rejected_not_raised() -> None:
    booth = make_booth(0)
    broken = replace(booth.observations[0], camera_from_cube=np.full((4, 4), np.nan))
    foreign = replace(booth.observations[1], serial="999999999999")
    duplicate = booth.observations[2]
    extraction = RejectedObservation(booth.rows[0][0], "p99", "cube not found")
    observations = [broken, foreign, *booth.observations[1:], duplicate]
    result = calibrate_paper(observations, booth.rows, rejected=[extraction])
    reasons = {(r.serial, r.position): r.reason for r in result.rejected}
    assert (broken.serial, broken.position) in reasons
    assert "not in any row" in reasons[(foreign.serial, foreign.position)]
    assert "duplicate" in reasons[(duplicate.serial, duplicate.position)]
    assert result.rejected[0] == extraction
    assert not result.uncalibrated


def test_no_observations_at_all() -> None:
    booth = make_booth(0)
    result = calibrate_paper([], booth.rows)
    assert not result.cameras
    assert len(result.uncalibrated) == 12
    assert result.metrics.total.position_error_mm is None


def test_is_deterministic() -> None:
    booth = make_booth(2)
    params = GraphParams(max_iterations=4, seed=5)  # sampled hypotheses, not exhaustive
    first = calibrate_paper(booth.observations, booth.rows, params=params)
    second = calibrate_paper(booth.observations, booth.rows, params=params)
    for a, b in zip(first.cameras, second.cameras, strict=True):
        assert np.array_equal(a.T_reference_from_camera, b.T_reference_from_camera)
    assert_accurate(first, booth)


@pytest.mark.parametrize(
    ("rows", "reference", "scale", "match"),
    [
        ([], None, None, "non-empty"),
        ([["a"], []], None, None, "non-empty"),
        ([["a", "b"], ["b"]], None, None, "twice"),
        ([["a", "b"]], "c", None, "reference camera c"),
        ([["a", "b"]], None, {"c": 1.0}, "depth_scale"),
        ([["a", "b"]], None, {"a": 0.0}, "depth_scale"),
    ],
)
def test_programmer_errors_raise(
    rows: list[list[str]], reference: str | None, scale: dict[str, float] | None, match: str
) -> None:
    with pytest.raises(CalibrationError, match=match):
        calibrate_paper([], rows, reference=reference, depth_scale=scale)


def test_params_are_validated() -> None:
    with pytest.raises(CalibrationError, match="min_inliers"):
        GraphParams(min_inliers=1)
    with pytest.raises(CalibrationError, match="distance_threshold_mm"):
        GraphParams(distance_threshold_mm=0.0)

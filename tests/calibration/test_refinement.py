"""The global method: Jacobian, accuracy, cube symmetries, outliers, uncertainty and the held-out verdict."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.graph_calibration import calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.refinement import (
    OUTLIER_PREFIX,
    CameraState,
    GlobalRefinement,
    Problem,
    RefinementParams,
    assemble_result,
    build_problem,
    initial_vector,
    jacobian_matrix,
    make_layout,
    make_preconditioner,
    make_sparsity,
    refine_global,
    refine_global_details,
    residual_vector,
    solve,
)
from calibration.result import CalibrationResult
from calibration.transforms import invert_transform, make_transform
from calibration.uncertainty import (
    FAILED_HELDOUT_MM,
    TARGET_DEG,
    TARGET_MM,
    FoldModel,
    HeldOutError,
    ModelSpread,
    PoseUncertainty,
    clearly_better,
    holdout_check,
    holdout_folds,
    verdict,
)
from tests.calibration.synthetic import (
    CUBE_HEIGHTS_M,
    SyntheticBooth,
    booth_cameras,
    make_booth,
    observe,
    perturb_cube,
)
from tests.calibration.test_depth_model import INTRINSICS

MAX_ROTATION_DEG = 0.03  # 1 mm point noise, 24 positions: the global solve lands within this
MAX_TRANSLATION_MM = 0.8
JACOBIAN_STEP = 1e-7  # central differences: truncation ~1e-14, rounding ~1e-9 relative
JACOBIAN_TOLERANCE = 1e-5  # relative to the largest entry
FAST_POINTS_PER_FACE = 100  # a third of the synthetic faces' points: enough here, and keeps the module fast
FAST = RefinementParams(max_points_per_face=FAST_POINTS_PER_FACE, holdout_folds=0)


def _intrinsics(booth: SyntheticBooth) -> dict:
    return {serial: INTRINSICS for row in booth.rows for serial in row}


def _start(initial: CalibrationResult) -> tuple[dict, dict, dict]:
    cameras = {c.serial: CameraState(c.T_reference_from_camera, DepthCorrection(1.0)) for c in initial.cameras}
    cubes = {pose.position: pose.T_reference_from_cube for pose in initial.cube_poses}
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    return cameras, cubes, symmetries


@cache
def paper_solution() -> CalibrationResult:
    booth = make_booth()
    return calibrate_paper(booth.observations, booth.rows)


@cache
def global_details() -> GlobalRefinement:
    booth = make_booth()
    params = RefinementParams(max_points_per_face=FAST_POINTS_PER_FACE)
    return refine_global_details(booth.observations, paper_solution(), params, _intrinsics(booth))


@cache
def global_solution() -> CalibrationResult:
    booth = make_booth()
    return assemble_result(paper_solution(), global_details(), booth.rows, _intrinsics(booth))


def assert_jacobian_matches_finite_differences(problem: Problem) -> None:
    """The analytic Jacobian, with and without the preconditioner, against central differences,
    away from the start (where the left Jacobians are not the identity)."""
    layout = make_layout(problem)
    sparsity = make_sparsity(problem, layout)
    x = initial_vector(problem, layout) + np.random.default_rng(1).normal(0, 1e-2, layout.size)
    for preconditioner in (None, make_preconditioner(problem, layout, x)):
        matrix = preconditioner.matrix.toarray() if preconditioner else np.eye(layout.size)
        analytic = jacobian_matrix(problem, layout, sparsity, x, preconditioner).toarray()
        step = JACOBIAN_STEP * matrix
        numeric = np.column_stack([
            (residual_vector(problem, layout, x + step[:, j]) - residual_vector(problem, layout, x - step[:, j]))
            / (2 * JACOBIAN_STEP)
            for j in range(layout.size)
        ])
        np.testing.assert_allclose(analytic, numeric, atol=JACOBIAN_TOLERANCE * np.abs(numeric).max())


def test_analytic_jacobian_matches_finite_differences() -> None:
    booth = make_booth()
    params = RefinementParams(max_points_per_face=4, min_field_observations=1)
    cameras, cubes, symmetries = _start(paper_solution())
    problem = build_problem(
        booth.observations[:40], cameras, cubes, symmetries, booth.reference, params, _intrinsics(booth)
    )
    assert_jacobian_matches_finite_differences(problem)


def test_finite_differences_on_the_sparsity_pattern_reach_the_same_optimum() -> None:
    booth = make_booth()
    params = RefinementParams(max_points_per_face=20)
    cameras, cubes, symmetries = _start(paper_solution())
    problem = build_problem(booth.observations, cameras, cubes, symmetries, booth.reference, params, _intrinsics(booth))
    analytic, numeric = solve(problem, params), solve(problem, params, jacobian="2-point")
    np.testing.assert_allclose(analytic.x, numeric.x, atol=1e-6)
    with pytest.raises(CalibrationError, match="jacobian"):
        solve(problem, params, jacobian="3-point")


def test_global_solution_is_accurate_and_keeps_the_result_contract() -> None:
    booth = make_booth()
    result = global_solution()
    errors = ground_truth_errors(result.transforms, booth.truth, booth.reference)

    assert result.method == "global" and len(result.cameras) == 12 and not result.uncalibrated
    assert errors.max_rotation_deg < MAX_ROTATION_DEG, errors
    assert errors.max_translation_mm < MAX_TRANSLATION_MM, errors
    assert [c.serial for c in result.cameras] == [c.serial for c in paper_solution().cameras]
    np.testing.assert_allclose(result.camera(booth.reference).T_reference_from_camera, np.eye(4), atol=1e-12)
    for camera in result.cameras:
        assert camera.depth_correction is not None
        assert abs(camera.total_depth_scale - 1) < 1e-3  # no bias was injected
        assert camera.verdict == "ok", camera.verdict_reason
        assert camera.heldout_mm is not None and camera.heldout_deg is not None
        if camera.serial != booth.reference:
            assert 0 < camera.uncertainty_deg < MAX_ROTATION_DEG and 0 < camera.uncertainty_mm < MAX_TRANSLATION_MM
    assert {pose.position for pose in result.cube_poses} == set(booth.world_from_cube)


def test_uncertainty_grows_with_the_point_noise() -> None:
    quiet, noisy = make_booth(noise_m=0.001), make_booth(noise_m=0.003)
    params = replace(FAST, depth_self_calibration=False)
    sigmas = []
    for booth in (quiet, noisy):
        initial = calibrate_paper(booth.observations, booth.rows)
        result = refine_global(booth.observations, initial, booth.rows, params, _intrinsics(booth))
        sigmas.append(np.median([c.uncertainty_mm for c in result.cameras if c.serial != booth.reference]))
        assert result.camera(booth.reference).uncertainty_mm == 0.0
    assert sigmas[1] / sigmas[0] == pytest.approx(3.0, rel=0.3)


@cache
def rotated_cube_booth(seed: int = 2, positions: int = 24) -> SyntheticBooth:
    """The booth with the cube turned every way (on an edge, on a corner), not just resting on a face."""
    rng = np.random.default_rng(seed)
    rows, world_from_camera = booth_cameras()
    reference = rows[0][0]
    reference_from_world = invert_transform(world_from_camera[reference])
    truth = {serial: reference_from_world @ pose for serial, pose in world_from_camera.items()}
    cubes, observations = {}, []
    for k in range(positions):
        centre = [*rng.uniform(-0.2, 0.2, 2), CUBE_HEIGHTS_M[k % len(CUBE_HEIGHTS_M)]]
        cubes[f"p{k:02d}"] = make_transform(Rotation.random(random_state=rng), centre)
        for serial, world_from_cam in world_from_camera.items():
            seen = observe(serial, f"p{k:02d}", invert_transform(world_from_cam) @ cubes[f"p{k:02d}"], rng)
            if seen is not None:
                observations.append(seen)
    return SyntheticBooth(rows, reference, world_from_camera, truth, cubes, tuple(observations))


def test_symmetries_are_resolved_for_rotated_cubes() -> None:
    booth = rotated_cube_booth()
    initial = calibrate_paper(booth.observations, booth.rows)
    result = refine_global(booth.observations, initial, booth.rows, FAST, _intrinsics(booth))
    errors = ground_truth_errors(result.transforms, booth.truth, booth.reference)

    assert len(result.cameras) == 12, result.uncalibrated
    # Fewer cameras see each tilted cube with three good faces, so the bounds are looser.
    assert errors.max_rotation_deg < 2 * MAX_ROTATION_DEG, errors
    assert errors.max_translation_mm < 2 * MAX_TRANSLATION_MM, errors
    # In the true frames, every camera's resolved cube at a position must be the same cube rotation.
    by_position: dict[str, list[np.ndarray]] = {}
    for observation in booth.observations:
        symmetry = cube_rotations()[result.symmetry_index(observation.serial, observation.position)]
        rotation = booth.truth[observation.serial][:3, :3] @ observation.camera_from_cube[:3, :3] @ symmetry
        by_position.setdefault(observation.position, []).append(rotation)
    for rotations in by_position.values():
        angles = Rotation.from_matrix(np.array(rotations[1:])) * Rotation.from_matrix(rotations[0]).inv()
        assert np.degrees(angles.magnitude()).max() < 1.0
    # Some camera pairs never see a common face; the cube model links them anyway.
    faces_seen = {}
    for observation in booth.observations:
        symmetry = result.symmetry_index(observation.serial, observation.position)
        faces_seen[(observation.serial, observation.position)] = set(np.argmax(cube_rotations()[symmetry], axis=1))
    assert any(
        not (faces_seen[(a.serial, a.position)] & faces_seen[(b.serial, b.position)])
        for a in booth.observations
        for b in booth.observations
        if a.position == b.position and a.serial < b.serial
    )


def test_an_observation_far_off_after_the_solve_is_dropped_and_the_solve_repeated() -> None:
    booth = make_booth()
    victim = next(o for o in booth.observations if o.serial == "213622070203")
    # Within the paper's RANSAC thresholds (10 mm, 1 deg), far beyond the global solve's residuals.
    moved = perturb_cube(victim, angle_deg=0.5, shift_m=0.008, rng=np.random.default_rng(4))
    observations = [moved if o is victim else o for o in booth.observations]
    initial = calibrate_paper(observations, booth.rows)
    assert (victim.serial, victim.position) not in {(o.serial, o.position) for o in initial.outliers}

    result = refine_global(observations, initial, booth.rows, FAST, _intrinsics(booth))

    dropped = [o for o in result.outliers if o.reason.startswith(OUTLIER_PREFIX)]
    assert [(o.serial, o.position) for o in dropped] == [(victim.serial, victim.position)]
    assert dropped[0].distance_mm > 3.0
    # The repeated solve lands where a solve that never saw the bad observation lands.
    clean = [o for o in booth.observations if o is not victim]
    without = refine_global(clean, initial, booth.rows, FAST, _intrinsics(booth))
    for camera in result.cameras:
        other = without.camera(camera.serial).T_reference_from_camera
        np.testing.assert_allclose(camera.T_reference_from_camera, other, atol=1e-6)


def test_cameras_the_graph_could_not_place_stay_uncalibrated() -> None:
    booth = make_booth().without(lambda o: o.serial == "213622070304")
    initial = calibrate_paper(booth.observations, booth.rows)
    result = refine_global(booth.observations, initial, booth.rows, FAST)

    assert [c.serial for c in result.uncalibrated] == ["213622070304"]
    assert result.uncalibrated == initial.uncalibrated
    assert all(not c.depth_correction.has_field for c in result.cameras)  # no intrinsics: scales only


def test_nothing_to_refine_without_the_reference_camera() -> None:
    booth = make_booth().without(lambda o: o.serial == "213622070101")
    initial = calibrate_paper(booth.observations, booth.rows)
    result = refine_global(booth.observations, initial, booth.rows)
    assert result.method == "global" and not result.cameras and len(result.uncalibrated) == 12


def test_holdout_folds_leave_out_whole_bands_of_height() -> None:
    rng = np.random.default_rng(5)
    # 6 heights x 4 captures, moved a few centimetres sideways; the booth's frame need not be level.
    tilt = Rotation.from_euler("xy", [20, -10], degrees=True)
    centres = {f"h{h}-c{c}": tilt.apply([*rng.normal(0, 0.04, 2), 0.4 + 0.2 * h]) for h in range(6) for c in range(4)}

    folds = holdout_folds(centres, 3)

    assert sorted(sum(folds, ())) == sorted(centres)
    assert [sorted({p.split("-")[0] for p in fold}) for fold in folds] == [["h0", "h1"], ["h2", "h3"], ["h4", "h5"]]
    assert len(holdout_folds(centres, 4)) == 4
    assert holdout_folds(dict(list(centres.items())[:1]), 4) == []


def test_holdout_check_predicts_a_turned_camera_and_clears_the_others() -> None:
    booth = make_booth()
    symmetries = {(s.serial, s.position): s.index for s in paper_solution().symmetries}
    turned = "213622070203"
    turn_deg = 0.3
    transforms = dict(booth.truth)
    # A camera turned about its own centre: its centre is right, its rotation is off by turn_deg.
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec(np.radians(turn_deg) * np.array([0.0, 0.6, 0.8])).as_matrix()
    transforms[turned] = transforms[turned] @ turn
    # ...and one shifted by 5 mm: its rotation is right, its centre is off.
    shifted = "213622070302"
    transforms[shifted] = make_transform(np.eye(3), [0.005, 0.0, 0.0]) @ transforms[shifted]
    model = FoldModel(transforms, {s: DepthCorrection(1.0) for s in transforms})
    folds = holdout_folds({p.position: p.T_reference_from_cube[:3, 3] for p in paper_solution().cube_poses}, 4)

    heldout = holdout_check(booth.observations, symmetries, folds, lambda _: model)

    assert heldout[turned].predicted_deg == pytest.approx(turn_deg, abs=0.05)
    assert heldout[turned].predicted_mm < TARGET_MM
    assert heldout[shifted].predicted_mm == pytest.approx(5.0, abs=1.0)
    assert heldout[shifted].predicted_deg < TARGET_DEG
    for serial, error in heldout.items():
        rating, _ = verdict(serial == booth.reference, 24, PoseUncertainty(0.01, 0.1), error)
        assert (rating == "ok") == (serial not in (turned, shifted)), (serial, error)


GOOD = {"predicted_mm": 0.6, "predicted_deg": 0.04}
APART = ModelSpread(TARGET_DEG * 1.5, 0.5)


@pytest.mark.parametrize(
    ("heldout", "spread", "sigma_deg", "positions", "expected"),
    [
        (HeldOutError("s", 0.2, 0.02, 20, **GOOD), None, 0.01, 20, "ok"),
        # A noisy single view is not a wrong pose: the consistency alone does not make a camera weak...
        (HeldOutError("s", TARGET_MM * 1.5, TARGET_DEG * 1.5, 20, **GOOD), None, 0.01, 20, "ok"),
        # ...but two depth models the check cannot tell apart that disagree on its pose do.
        (HeldOutError("s", 0.2, 0.02, 20, **GOOD), APART, 0.01, 20, "weak"),
        (HeldOutError("s", 0.2, 0.02, 20, predicted_mm=TARGET_MM * 1.5, predicted_deg=0.04), None, 0.01, 20, "weak"),
        (HeldOutError("s", 0.2, 0.02, 20, predicted_mm=0.6, predicted_deg=TARGET_DEG * 1.5), None, 0.01, 20, "weak"),
        (HeldOutError("s", FAILED_HELDOUT_MM * 2, 0.02, 20, **GOOD), None, 0.01, 20, "failed"),
        (HeldOutError("s", 0.2, 0.02, 20, **GOOD), None, 0.5, 20, "weak"),
        (HeldOutError("s", 0.2, 0.02, 20, **GOOD), None, 0.01, 2, "weak"),
        (HeldOutError("s", None, None, 0), None, 0.01, 20, "weak"),
        (None, None, 0.01, 20, "weak"),
    ],
)
def test_verdict_is_ok_only_within_the_product_target(
    heldout: HeldOutError | None, spread: ModelSpread | None, sigma_deg: float, positions: int, expected: str
) -> None:
    rating, reason = verdict(False, positions, PoseUncertainty(sigma_deg, 0.1), heldout, spread)
    assert rating == expected and reason


def test_the_reference_is_not_judged_by_a_predicted_error_of_its_own_pose() -> None:
    heldout = HeldOutError("s", 0.2, 0.05, 20, predicted_mm=TARGET_MM * 2, predicted_deg=0.05)
    assert verdict(True, 20, PoseUncertainty(0.0, 0.0), heldout)[0] == "ok"
    assert verdict(False, 20, PoseUncertainty(0.01, 0.1), heldout)[0] == "weak"


def test_params_are_validated() -> None:
    for bad in (
        {"robust_loss": "l3"},
        {"field_prior_rms": 0.0},
        {"holdout_folds": 1},
        {"max_points_per_face": 2},
        {"field_order": 0},
    ):
        with pytest.raises(CalibrationError):
            RefinementParams(**bad)


def test_field_kept_only_where_held_out_error_improves() -> None:
    details = global_details()
    assert details.heldout_rigid and details.heldout_field
    for serial, state in details.fit.solution.cameras.items():
        improves = details.heldout_field[serial].combined_mm <= details.heldout_rigid[serial].combined_mm
        assert state.correction.has_field == improves == (serial in details.field_cameras), serial
        chosen = details.heldout_field[serial] if improves else details.heldout_rigid[serial]
        assert details.heldout[serial] == chosen
        other = details.heldout_rigid[serial] if improves else details.heldout_field[serial]
        # the other model's pose counts only where the held-out check could not choose between them
        assert (serial in details.model_spread) == (not clearly_better(chosen, other)), serial

"""Partial views (one or two cube faces) on the synthetic booth with the cube level with the middle
row: placement on the cube poses, symmetry of one-face views, outliers, and the global solve."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from calibration.cube_symmetry import cube_rotations
from calibration.graph_calibration import CUBE_POSES_STAGE, GraphParams, calibrate_paper
from calibration.metrics import ground_truth_errors
from calibration.observation import CubeObservation, FacePlane
from calibration.refinement import RefinementParams, build_problem, refine_global
from calibration.result import CalibrationResult
from calibration.transforms import apply_transform, make_transform
from tests.calibration.synthetic import SyntheticBooth, make_level_booth
from tests.calibration.test_depth_model import INTRINSICS
from tests.calibration.test_refinement import _start, assert_jacobian_matches_finite_differences

SEEDS = (0, 1, 2, 3)
# Measured over SEEDS, worst camera against the truth (1 mm point noise, 18 positions, the middle
# row level with the cube at 16): the paper's graph 0.085 deg / 1.66 mm; the global solve (rigid
# and scale, the synthetic depth has no field) 0.031 deg / 0.75 mm; a middle-row camera left with
# only its two-face views, 0.082 deg / 1.60 mm. Bounds are 1.5x.
PAPER_MAX = (0.13, 2.5)
GLOBAL_MAX = (0.047, 1.1)
PARTIAL_ONLY_MAX = (0.12, 2.4)
# A middle-row camera with only 3 or 4 two-face views (each camera of the row, seeds 0-3): placed
# on the cube poses at most 0.251 deg / 4.23 mm off, 0.138 deg / 2.46 mm after the global solve.
FEW_VIEWS_PAPER_MAX = (0.38, 6.3)
FEW_VIEWS_GLOBAL_MAX = (0.21, 3.7)
RIGID = RefinementParams(max_points_per_face=100, holdout_folds=0, depth_self_calibration=False)
TOWEL_OFFSET_M = 0.3  # a green towel on a wall seen as one "face", this far from the cube's


@cache
def paper(seed: int) -> CalibrationResult:
    booth = make_level_booth(seed)
    return calibrate_paper(booth.observations, booth.rows)


def worst(result: CalibrationResult, booth: SyntheticBooth, serials: list[str] | None = None) -> tuple[float, float]:
    errors = ground_truth_errors(result.transforms, booth.truth, booth.reference)
    assert not errors.missing
    chosen = [e for e in errors.cameras if serials is None or e.serial in serials]
    return max(e.rotation_deg for e in chosen), max(e.translation_mm for e in chosen)


def only_partial(booth: SyntheticBooth, serial: str) -> list[CubeObservation]:
    """The booth's observations with the complete views of one camera left out."""
    return [o for o in booth.observations if not (o.serial == serial and o.complete)]


def test_the_level_booth_has_partial_views() -> None:
    booth = make_level_booth(0)
    middle = [o for o in booth.observations if booth.row_of(o.serial) == 2]
    assert sum(not o.complete for o in middle) > 3 * sum(o.complete for o in middle)
    assert any(len(o.faces) == 1 for o in booth.observations)


@pytest.mark.parametrize("seed", SEEDS)
def test_every_camera_is_calibrated_through_the_cube_poses(seed: int) -> None:
    booth = make_level_booth(seed)
    result = paper(seed)
    assert not result.uncalibrated and not result.outliers
    rotation_deg, translation_mm = worst(result, booth)
    assert rotation_deg < PAPER_MAX[0] and translation_mm < PAPER_MAX[1]
    for link in result.links:
        if link.stage == CUBE_POSES_STAGE:  # placed on the cube poses, from the reference frame
            assert link.parent == booth.reference and len(link.inliers) >= 3


def place_with_few_views(
    seed: int, shared: int
) -> tuple[SyntheticBooth, str, list[CubeObservation], CalibrationResult]:
    """Seed ``seed``'s booth with middle-row camera ``seed`` left only ``shared`` two-face views, placed."""
    booth = make_level_booth(seed)
    serial = booth.rows[1][seed]
    kept = [o for o in booth.observations if o.serial == serial and len(o.faces) == 2 and o.pose_known][:shared]
    observations = [o for o in booth.observations if o.serial != serial] + kept
    placed = calibrate_paper(observations, booth.rows)
    assert not placed.uncalibrated
    link = next(link for link in placed.links if link.child == serial)
    assert link.stage == CUBE_POSES_STAGE and len(link.inliers) == shared
    rotation_deg, translation_mm = worst(placed, booth, [serial])
    assert rotation_deg < FEW_VIEWS_PAPER_MAX[0] and translation_mm < FEW_VIEWS_PAPER_MAX[1]
    return booth, serial, observations, placed


@pytest.mark.parametrize("seed", SEEDS)
def test_a_camera_that_sees_two_faces_at_four_shared_positions_is_calibrated(seed: int) -> None:
    booth, serial, observations, placed = place_with_few_views(seed, 4)
    refined = refine_global(observations, placed, booth.rows, RIGID)
    rotation_deg, translation_mm = worst(refined, booth, [serial])
    assert rotation_deg < FEW_VIEWS_GLOBAL_MAX[0] and translation_mm < FEW_VIEWS_GLOBAL_MAX[1]


@pytest.mark.parametrize("seed", SEEDS)
def test_three_shared_two_face_views_are_enough_to_place_a_camera(seed: int) -> None:
    place_with_few_views(seed, 3)


def test_a_camera_with_two_shared_partial_views_is_not_guessed() -> None:
    booth = make_level_booth(1)
    serial = booth.rows[1][2]
    kept = [o for o in booth.observations if o.serial == serial and len(o.faces) == 2][:2]
    result = calibrate_paper([o for o in booth.observations if o.serial != serial] + kept, booth.rows)
    assert [u.serial for u in result.uncalibrated] == [serial]
    reason = result.uncalibrated[0].reason
    assert "nor on the cube poses of the calibrated cameras" in reason and "(need 3)" in reason


@pytest.mark.parametrize("seed", SEEDS)
def test_one_face_views_are_given_the_face_they_show(seed: int) -> None:
    booth = make_level_booth(seed)
    result = paper(seed)
    cubes = {pose.position: pose.T_reference_from_cube for pose in result.cube_poses}
    one_face = [o for o in booth.observations if len(o.faces) == 1 and o.position in cubes]
    assert one_face
    for observation in one_face:
        symmetry = cube_rotations()[result.symmetry_index(observation.serial, observation.position)]
        # Face +x of the view's labelling is, in the common one, the cube face with normal S[0].
        seen = booth.truth[observation.serial][:3, :3] @ observation.faces[0].normal
        model = cubes[observation.position][:3, :3] @ symmetry[0]
        assert np.degrees(np.arccos(min(1.0, seen @ model))) < 1.0


def test_a_green_patch_seen_as_one_face_is_an_outlier() -> None:
    booth = make_level_booth(0)
    towel = next(o for o in booth.observations if len(o.faces) == 1 and booth.row_of(o.serial) == 2)
    face = towel.faces[0]
    away = make_transform(np.eye(3), -face.normal * TOWEL_OFFSET_M)  # the same patch, 0.3 m behind the face
    moved = replace(
        towel,
        camera_from_cube=away @ towel.camera_from_cube,
        faces=(FacePlane(face.normal, face.centroid - face.normal * TOWEL_OFFSET_M,
                         apply_transform(away, face.points), face.rms_m),),
    )
    observations = [moved if o is towel else o for o in booth.observations]
    result = calibrate_paper(observations, booth.rows)
    outlier = next(o for o in result.outliers if (o.serial, o.position) == (towel.serial, towel.position))
    assert "1-face view disagrees with the cube the other cameras fix" in outlier.reason
    assert outlier.distance_mm == pytest.approx(TOWEL_OFFSET_M * 1000, abs=5.0)
    assert not result.uncalibrated


def test_a_two_face_view_with_a_wrong_outline_is_an_outlier() -> None:
    booth = make_level_booth(0)
    placed = paper(0)
    bad = next(
        o
        for o in booth.observations
        if len(o.faces) == 2 and o.pose_known and not any(link.child == o.serial for link in placed.links
                                                         if link.stage == CUBE_POSES_STAGE)
    )
    shift = make_transform(np.eye(3), bad.camera_from_cube[:3, 2] * 0.05)  # 50 mm along its edge
    wrong = replace(bad, camera_from_cube=shift @ bad.camera_from_cube)
    result = calibrate_paper([wrong if o is bad else o for o in booth.observations], booth.rows)
    assert (bad.serial, bad.position) in {(o.serial, o.position) for o in result.outliers}


@pytest.mark.parametrize("seed", SEEDS)
def test_the_global_solve_uses_partial_views(seed: int) -> None:
    booth = make_level_booth(seed)
    result = refine_global(booth.observations, paper(seed), booth.rows, RIGID)
    assert not result.uncalibrated
    rotation_deg, translation_mm = worst(result, booth)
    assert rotation_deg < GLOBAL_MAX[0] and translation_mm < GLOBAL_MAX[1]


@pytest.mark.parametrize("seed", SEEDS)
def test_a_camera_with_only_two_face_views_is_held_along_their_edges_by_the_outline(seed: int) -> None:
    booth = make_level_booth(seed)
    serial = booth.rows[1][seed % 4]
    observations = only_partial(booth, serial)
    result = refine_global(observations, calibrate_paper(observations, booth.rows), booth.rows, RIGID)
    rotation_deg, translation_mm = worst(result, booth, [serial])
    assert rotation_deg < PARTIAL_ONLY_MAX[0] and translation_mm < PARTIAL_ONLY_MAX[1]


def test_a_camera_with_only_partial_views_keeps_a_rigid_pose() -> None:
    booth = make_level_booth(1)
    serial = booth.rows[1][1]
    observations = only_partial(booth, serial)
    cameras, cubes, symmetries = _start(calibrate_paper(observations, booth.rows))
    intrinsics = {s: INTRINSICS for row in booth.rows for s in row}
    problem = build_problem(observations, cameras, cubes, symmetries, booth.reference, RefinementParams(), intrinsics)
    free = dict(zip(problem.serials, problem.field_free, strict=True))
    assert not free[serial]
    assert sum(free.values()) >= 8  # the cameras with complete views keep theirs


def test_the_outline_rows_have_an_exact_jacobian() -> None:
    booth = make_level_booth(2)
    params = RefinementParams(max_points_per_face=4, min_field_observations=1)
    cameras, cubes, symmetries = _start(paper(2))
    observations = [o for o in booth.observations if o.position in ("p00", "p01", "p02", "p05")]
    intrinsics = {s: INTRINSICS for row in booth.rows for s in row}
    problem = build_problem(observations, cameras, cubes, symmetries, booth.reference, params, intrinsics)
    assert np.any(problem.half_edges == 0)  # outline rows are in
    assert_jacobian_matches_finite_differences(problem)


def test_the_papers_thresholds_apply_to_the_placement() -> None:
    booth = make_level_booth(0)
    strict = calibrate_paper(booth.observations, booth.rows, params=GraphParams(min_inliers=30))
    assert all("nor on the cube poses" in u.reason for u in strict.uncalibrated if u.serial != booth.reference)

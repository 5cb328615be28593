"""The cube's 24 rotations and resolving which one relates two cameras' labellings."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.cube_symmetry import (
    SYMMETRY_COUNT,
    consistent_relative_pose,
    cube_rotations,
    nearest_symmetry,
    relative_pose_candidates,
    resolve_labelling,
    resolve_observation_symmetries,
    visible_face_indices,
)
from calibration.observation import FACE_NORMALS_CUBE
from calibration.transforms import invert_transform, random_transform, rotation_angle_deg, translation_distance_m
from tests.calibration.synthetic import make_booth

DISTANCE_THRESHOLD_M = 0.01
ANGLE_THRESHOLD_RAD = np.radians(1.0)


def _index_of(matrix: np.ndarray) -> int:
    matches = np.flatnonzero(np.all(np.isclose(cube_rotations(), matrix), axis=(1, 2)))
    assert len(matches) == 1
    return int(matches[0])


def test_the_24_rotations_form_a_group() -> None:
    rotations = cube_rotations()
    assert rotations.shape == (SYMMETRY_COUNT, 3, 3)
    assert np.allclose(rotations[0], np.eye(3))
    assert np.allclose(np.linalg.det(rotations), 1.0)
    assert np.allclose(np.swapaxes(rotations, 1, 2) @ rotations, np.eye(3))
    assert len({tuple(r.ravel()) for r in rotations}) == SYMMETRY_COUNT
    for a in rotations:
        _index_of(a.T)  # inverses are in the group
        for b in rotations:
            _index_of(a @ b)  # closed under composition


def test_rotations_are_read_only() -> None:
    with pytest.raises(ValueError, match="read-only"):
        cube_rotations()[0, 0, 0] = 2.0


def test_nearest_symmetry_names_a_perturbed_symmetry() -> None:
    rng = np.random.default_rng(0)
    wobble = np.array([random_transform(rng, max_angle_deg=30)[:3, :3] for _ in range(SYMMETRY_COUNT)])
    indices, angles = nearest_symmetry(cube_rotations() @ wobble)
    assert np.array_equal(indices, np.arange(SYMMETRY_COUNT))
    assert np.all(angles < np.radians(30.0 + 1e-6))


def two_cameras(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cube poses (P, 4, 4) of two cameras at their shared positions, and the true a_from_b."""
    booth = make_booth(seed)
    a, b = booth.rows[0][0], booth.rows[0][2]  # opposite pillars: no face in common
    seen_a = {o.position: o for o in booth.observations if o.serial == a}
    seen_b = {o.position: o for o in booth.observations if o.serial == b}
    shared = sorted(set(seen_a) & set(seen_b))
    assert len(shared) >= 5
    a_from_b = invert_transform(booth.truth[a]) @ booth.truth[b]
    return (
        np.array([seen_a[p].camera_from_cube for p in shared]),
        np.array([seen_b[p].camera_from_cube for p in shared]),
        a_from_b,
    )


def test_candidates_contain_the_truth() -> None:
    a_from_cubes, b_from_cubes, a_from_b = two_cameras()
    candidates = relative_pose_candidates(a_from_cubes[0], b_from_cubes[0])
    angles_deg = np.array([rotation_angle_deg(a_from_b, c) for c in candidates])
    best = int(np.argmin(angles_deg))
    # One position's pose noise (~0.1 deg) moves a camera 2 m away by a few mm.
    assert angles_deg[best] < 0.5
    assert translation_distance_m(a_from_b, candidates[best]) < 0.01
    assert np.all(np.delete(angles_deg, best) > 89.0)  # every other candidate is a quarter turn off or more


def test_consistency_across_positions_picks_the_true_relative_pose() -> None:
    a_from_cubes, b_from_cubes, a_from_b = two_cameras()
    consensus = consistent_relative_pose(a_from_cubes, b_from_cubes, DISTANCE_THRESHOLD_M, ANGLE_THRESHOLD_RAD)
    assert consensus.inliers.all()
    assert not consensus.ambiguous
    assert rotation_angle_deg(a_from_b, consensus.a_from_b) < 0.5
    assert translation_distance_m(a_from_b, consensus.a_from_b) < 0.005
    # The reported symmetries really do map b's labelling onto a's at every position.
    for a_from_cube, b_from_cube, k in zip(a_from_cubes, b_from_cubes, consensus.symmetries, strict=True):
        mismatch = (a_from_cube[:3, :3] @ cube_rotations()[k]).T @ a_from_b[:3, :3] @ b_from_cube[:3, :3]
        assert nearest_symmetry(mismatch)[1] < np.radians(0.5)


def test_one_position_alone_cannot_choose() -> None:
    a_from_cubes, b_from_cubes, _ = two_cameras()
    consensus = consistent_relative_pose(a_from_cubes[:1], b_from_cubes[:1], DISTANCE_THRESHOLD_M, ANGLE_THRESHOLD_RAD)
    assert consensus.ambiguous


def test_cube_turned_about_one_vertical_line_is_ambiguous() -> None:
    booth = make_booth(seed=0, centred=True)
    a, b = booth.rows[0][0], booth.rows[0][1]
    seen_a = {o.position: o for o in booth.observations if o.serial == a}
    seen_b = {o.position: o for o in booth.observations if o.serial == b}
    shared = sorted(set(seen_a) & set(seen_b))
    consensus = consistent_relative_pose(
        np.array([seen_a[p].camera_from_cube for p in shared]),
        np.array([seen_b[p].camera_from_cube for p in shared]),
        DISTANCE_THRESHOLD_M,
        ANGLE_THRESHOLD_RAD,
    )
    assert consensus.ambiguous


def test_resolve_labelling_undoes_random_relabellings() -> None:
    rng = np.random.default_rng(3)
    pose = random_transform(rng)
    relabel = rng.integers(0, SYMMETRY_COUNT, 10)
    poses = np.array([pose] * 10)
    poses[:, :3, :3] = poses[:, :3, :3] @ cube_rotations()[relabel]
    indices = resolve_labelling(poses, anchor=0)
    resolved = poses[:, :3, :3] @ cube_rotations()[indices]
    assert indices[0] == 0
    assert np.allclose(resolved, resolved[0])


def test_resolved_observations_agree_on_the_cube_at_each_position() -> None:
    booth = make_booth(seed=1)
    order = [serial for row in booth.rows for serial in row]
    resolved = resolve_observation_symmetries(booth.observations, booth.truth, order)
    assert len(resolved) == len(booth.observations)
    world_from_reference = booth.world_from_camera[booth.reference]
    for o in booth.observations:
        pose = world_from_reference @ booth.truth[o.serial] @ o.camera_from_cube
        labelled = pose[:3, :3] @ cube_rotations()[resolved[(o.serial, o.position)]]
        anchor = next(x for x in order if (x, o.position) in resolved)
        anchor_obs = next(x for x in booth.observations if x.serial == anchor and x.position == o.position)
        anchor_pose = world_from_reference @ booth.truth[anchor] @ anchor_obs.camera_from_cube
        assert nearest_symmetry(labelled.T @ anchor_pose[:3, :3])[0] == 0


def test_visible_face_indices_follow_the_symmetry() -> None:
    for k, rotation in enumerate(cube_rotations()):
        # Face e_i of a pose relabelled by S has normal S^T e_i, i.e. row i of S, in the common labelling.
        assert np.array_equal(FACE_NORMALS_CUBE[visible_face_indices(k)], rotation)

"""Drift on a parked cube with its uncertainty, and re-location, on the synthetic level booth (two-
and one-face views among the complete ones): a quiet capture is explained by its uncertainty, a
bumped camera stands out and is put back, whatever it saw of the cube."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.drift import CalibrationSigma, DriftParams, fit_covariance, measure_drift, moved_cameras, relocate
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.transforms import invert_transform, make_transform, rotation_angle_deg, translation_distance_m
from tests.calibration.synthetic import SyntheticBooth, make_level_booth, perturb

SEEDS = (0, 1, 2)
# What a calibration of this booth predicts a new capture to (the synthetic truth is exact, so
# this stands for a calibration's held-out error): about what the default method reaches.
CALIBRATION = CalibrationSigma(mm=0.4, deg=0.03)
BUMP_MM, BUMP_DEG = 3.0, 0.3  # a small knock: below the default 5 mm / 0.5 deg thresholds at the camera
THRESHOLD_MM, THRESHOLD_DEG = 1.0, 0.1
RELOCATED_MAX = {3: (0.083, 1.3), 2: (0.19, 2.4)}  # deg, mm: 1.5x measured (see the test)
INDEPENDENT = DriftParams(pixels_per_sample=1.0)  # the synthetic points' noise is independent


def parked(booth: SyntheticBooth, position: str) -> list[CubeObservation]:
    return [o for o in booth.observations if o.position == position]


def serials(booth: SyntheticBooth) -> list[str]:
    return [s for row in booth.rows for s in row]


def knock(rng: np.random.Generator) -> np.ndarray:
    """``depth_from_moved`` (4, 4): BUMP_MM sideways and BUMP_DEG about a random axis."""
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    turn = Rotation.from_rotvec(np.radians(BUMP_DEG) * axis / np.linalg.norm(axis))
    return make_transform(turn.as_matrix(), BUMP_MM / 1000 * direction / np.linalg.norm(direction))


def bumped(observations: list[CubeObservation], serial: str, depth_from_moved: np.ndarray) -> list[CubeObservation]:
    """The capture as it is after camera ``serial`` moved by ``depth_from_moved``: its view is in the new frame."""
    return [perturb(o, invert_transform(depth_from_moved)) if o.serial == serial else o for o in observations]


def calibration(booth: SyntheticBooth) -> dict[str, CalibrationSigma]:
    return dict.fromkeys(serials(booth), CALIBRATION)


def miscalibrated(booth: SyntheticBooth, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The truth with each camera but the reference off as a calibration with ``CALIBRATION``'s
    error is: turned and moved about the booth's middle, where the cube is parked."""
    middle = booth.truth[booth.reference] @ np.linalg.inv(booth.world_from_camera[booth.reference]) @ [0, 0, 1.0, 1]
    transforms = {}
    for serial, pose in booth.truth.items():
        if serial == booth.reference:
            transforms[serial] = pose
            continue
        turn = Rotation.from_rotvec(rng.normal(0.0, np.radians(CALIBRATION.deg) / np.sqrt(3), 3)).as_matrix()
        shift = rng.normal(0.0, CALIBRATION.mm / 1000 / np.sqrt(3), 3)
        error = make_transform(turn, middle[:3] - turn @ middle[:3] + shift)
        transforms[serial] = error @ pose
    return transforms


@pytest.mark.parametrize("seed", SEEDS)
def test_a_quiet_capture_is_explained_by_its_uncertainty(seed: int) -> None:
    booth = make_level_booth(seed)
    transforms = miscalibrated(booth, np.random.default_rng(seed))
    significance, faces = [], set()
    for position in sorted(booth.world_from_cube):
        drift = measure_drift(parked(booth, position), transforms, serials(booth), calibration(booth), INDEPENDENT)
        for camera in drift.values():
            if camera.measured:
                significance.append(camera.significance)
                faces.add(camera.faces)
        assert not moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG)
    assert faces == {1, 2, 3}  # partial views are checked too
    # The deviate of a disagreement its covariance explains is half-normal: median 0.67, 1 in
    # 1,000 beyond 3.29. Measured over seeds 0-5: median 0.47-0.64 (noise is counted twice: the
    # calibration's error includes it), 0-1 of ~200 beyond 3.29, none beyond 4 (the default).
    assert np.mean(np.array(significance) > 3.29) < 0.01
    assert max(significance) < DriftParams().significance
    assert 0.3 < float(np.median(significance)) < 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_every_camera_that_saw_the_cube_with_two_others_is_checked(seed: int) -> None:
    booth = make_level_booth(seed)
    position = sorted(booth.world_from_cube)[seed]
    drift = measure_drift(parked(booth, position), booth.truth, serials(booth), calibration(booth))
    seen = {o.serial for o in parked(booth, position)}
    assert {s for s, d in drift.items() if d.measured} == seen
    for serial in set(serials(booth)) - seen:
        assert drift[serial].note == "did not see the parked cube"


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("faces", [3, 2])
def test_a_small_knock_is_found_and_put_back(seed: int, faces: int) -> None:
    booth = make_level_booth(seed)
    rng = np.random.default_rng(seed)
    position, observation = next(
        (o.position, o) for o in booth.observations if len(o.faces) == faces and o.pose_known
        and len(parked(booth, o.position)) >= 6
    )
    move = knock(rng)
    capture = bumped(parked(booth, position), observation.serial, move)
    drift = measure_drift(capture, booth.truth, serials(booth), calibration(booth))
    assert moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG) == [observation.serial]
    stable = [s for s in serials(booth) if s != observation.serial]
    pose = relocate(observation.serial, capture, booth.truth, stable, calibration(booth))
    truth = booth.truth[observation.serial] @ move
    # Back to within one capture's noise (1 mm points, the two-face outline 1 mm): measured at
    # most 0.055 deg / 0.86 mm with three faces, 0.127 deg / 1.56 mm with two.
    rotation_limit, translation_limit = RELOCATED_MAX[faces]
    assert rotation_angle_deg(pose, truth) < rotation_limit
    assert translation_distance_m(pose, truth) * 1000 < translation_limit


def test_a_one_face_view_checks_the_directions_its_plane_fixes() -> None:
    booth = make_level_booth(0)
    observation = next(o for o in booth.observations if len(o.faces) == 1 and len(parked(booth, o.position)) >= 6)
    capture = parked(booth, observation.position)
    normal = observation.faces[0].normal
    along = make_transform(np.eye(3), -normal * BUMP_MM / 1000)  # the camera moved towards its face
    drift = measure_drift(bumped(capture, observation.serial, along), booth.truth, serials(booth), calibration(booth))
    camera = drift[observation.serial]
    assert camera.faces == 1 and camera.observed == 3  # its plane: a tilt (2) and its distance (1)
    assert camera.mm == pytest.approx(BUMP_MM, abs=0.5)
    assert camera.significance > DriftParams().significance
    sideways = np.cross(normal, [0.0, 0.0, 1.0])
    across = make_transform(np.eye(3), sideways / np.linalg.norm(sideways) * BUMP_MM / 1000)
    drift = measure_drift(bumped(capture, observation.serial, across), booth.truth, serials(booth), calibration(booth))
    assert drift[observation.serial].mm < 0.5  # a slide in its own plane is not seen: not taken for one
    assert not moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG)


def test_a_second_bumped_camera_does_not_drag_the_others() -> None:
    booth = make_level_booth(1)
    position = max(booth.world_from_cube, key=lambda p: len(parked(booth, p)))
    capture = parked(booth, position)
    complete = [o.serial for o in capture if o.complete]
    rng = np.random.default_rng(4)
    for serial in complete[:2]:
        capture = bumped(capture, serial, make_transform(np.eye(3), rng.normal(size=3) * 0.01))
    drift = measure_drift(capture, booth.truth, serials(booth), calibration(booth))
    assert sorted(moved_cameras(drift, THRESHOLD_MM, THRESHOLD_DEG)) == sorted(complete[:2])


def test_the_calibrations_own_error_widens_the_uncertainty() -> None:
    booth = make_level_booth(2)
    capture = parked(booth, sorted(booth.world_from_cube)[0])
    tight = measure_drift(
        capture, booth.truth, serials(booth), dict.fromkeys(serials(booth), CalibrationSigma(0.1, 0.01))
    )
    loose = measure_drift(
        capture, booth.truth, serials(booth), dict.fromkeys(serials(booth), CalibrationSigma(1.0, 0.1))
    )
    for serial, camera in tight.items():
        if camera.measured:
            assert loose[serial].sigma_mm > camera.sigma_mm and loose[serial].significance < camera.significance


def test_fit_covariance_follows_the_faces_seen() -> None:
    booth = make_level_booth(0)
    by_faces = {len(o.faces): o for o in booth.observations if o.pose_known or len(o.faces) == 1}
    sigmas = {count: np.sqrt(np.linalg.eigvalsh(fit_covariance(o)[3:, 3:])) for count, o in by_faces.items()}
    assert sigmas[3].max() < 0.001  # three planes fix the centre to a fraction of a millimetre
    assert sigmas[2].max() == pytest.approx(by_faces[2].edge_centre_sigma_m, rel=0.05)  # the outline, along the edge
    assert np.sum(sigmas[1] > 0.5) == 2  # one plane: the centre is free in it


def test_params_are_validated() -> None:
    with pytest.raises(CalibrationError, match="min_others"):
        DriftParams(min_others=0)
    with pytest.raises(CalibrationError, match="significance"):
        DriftParams(significance=0.0)

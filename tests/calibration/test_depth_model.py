"""Depth self-calibration: the field model, corrections, and recovery of an injected scale and field."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from calibration.camera_model import Intrinsics
from calibration.depth_model import (
    DepthCorrection,
    correct_observations,
    field_basis,
    field_rms,
    field_terms,
    normalised_pixels,
    refit_cube_pose,
)
from calibration.errors import CalibrationError
from calibration.graph_calibration import calibrate_paper
from calibration.metrics import GroundTruthErrors, ground_truth_errors
from calibration.observation import CubeObservation
from calibration.refinement import GlobalRefinement, RefinementParams, refine_global_details
from calibration.result import CalibrationResult
from calibration.transforms import rotation_angle_deg
from tests.calibration.synthetic import HALF_FOV_RAD, SyntheticBooth, fit_cube, fit_face, make_booth

WIDTH, HEIGHT = 848, 480  # the synthetic booth's D435-like depth image
INTRINSICS = Intrinsics(
    WIDTH,
    HEIGHT,
    (WIDTH / 2) / np.tan(HALF_FOV_RAD[0]),
    (HEIGHT / 2) / np.tan(HALF_FOV_RAD[1]),
    (WIDTH - 1) / 2,
    (HEIGHT - 1) / 2,
)
SCALE_BIAS_MAX = 0.003  # the standard scenario's depth scale bias
FIELD_RMS = 0.001  # 0.1 % of depth, like D4xx non-flatness
SCALE_TOLERANCE = 0.001  # issue 5: every scale within 0.1 %
# What the recovered correction leaves of the injected error at the cube's pixels (relative depth):
# its shape (RMS about the mean) and its mean. The injected error is ~2e-3 RMS (scale bias and
# field); the mean that remains, a common offset of 1-5e-4, is the cube's size as the 1 mm point
# noise lets the booth measure it.
FIELD_SHAPE_TOLERANCE = 1.5e-4
FIELD_MEAN_TOLERANCE = 6e-4
MAX_ROTATION_DEG = 0.03
MAX_TRANSLATION_MM = 1.5  # the bound issue 5 sets on the standard virtual booth


def test_field_terms_exclude_the_constant_and_the_rms_is_exact() -> None:
    assert len(field_terms(2)) == 8 and (0, 0) not in field_terms(2)
    coeffs = np.linspace(-1e-3, 1e-3, 8)
    u, v = np.meshgrid(np.linspace(0, 1, 401), np.linspace(0, 1, 401))
    values = field_basis(np.column_stack([u.ravel(), v.ravel()])) @ coeffs
    assert field_rms(coeffs) == pytest.approx(np.sqrt(np.mean(values**2)), rel=1e-2)
    assert abs(values.mean()) < 1e-5  # every term has zero mean: the mean error is the scale's
    with pytest.raises(CalibrationError):
        field_terms(0)


def test_correction_applies_along_the_ray_and_round_trips() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform([-0.3, -0.2, 1.0], [0.3, 0.2, 1.5], (50, 3))
    correction = DepthCorrection(1.002, tuple(rng.normal(0, 1e-3, 8)), 2, WIDTH, HEIGHT)
    corrected = correction.apply(points, INTRINSICS)
    expected = points * (1.002 * (1 + field_basis(normalised_pixels(INTRINSICS, points)) @ correction.coeffs))[:, None]
    np.testing.assert_allclose(corrected, expected, rtol=1e-12)
    np.testing.assert_allclose(normalised_pixels(INTRINSICS, corrected), normalised_pixels(INTRINSICS, points))
    assert DepthCorrection.from_dict(correction.to_dict()) == correction
    scale_only = DepthCorrection(0.99)
    np.testing.assert_allclose(scale_only.apply(points, None), points * 0.99)
    assert scale_only.to_dict()["model"] == "scale" and scale_only.field_rms == 0.0


def test_refit_recovers_a_cube_from_scaled_points() -> None:
    observation = make_booth().observations[0]
    faces = [face.points / 1.01 for face in observation.faces]
    shrunk = refit_cube_pose(observation.camera_from_cube, faces, observation.edge_m)
    (restored,) = correct_observations(
        [
            replace(
                observation,
                camera_from_cube=shrunk,
                faces=tuple(
                    replace(face, points=points) for face, points in zip(observation.faces, faces, strict=True)
                ),
            )
        ],
        {observation.serial: DepthCorrection(1.01)},
    )
    assert rotation_angle_deg(restored.camera_from_cube, observation.camera_from_cube) < 0.01
    np.testing.assert_allclose(restored.camera_from_cube[:3, 3], observation.camera_from_cube[:3, 3], atol=2e-4)
    np.testing.assert_allclose(restored.points, observation.points, rtol=1e-12)


def _random_field(rng: np.random.Generator) -> np.ndarray:
    coeffs = rng.normal(size=8) / (1 + np.array([i + j for i, j in field_terms(2)]))  # low orders dominate
    return coeffs * FIELD_RMS / field_rms(coeffs)


def _distort(observation: CubeObservation, bias: float, coeffs: np.ndarray) -> CubeObservation:
    """The observation as a camera whose depth reads ``true * bias * (1 + field)`` would see it."""
    faces = []
    for face in observation.faces:
        factor = bias * (1 + field_basis(normalised_pixels(INTRINSICS, face.points)) @ coeffs)
        faces.append(fit_face(face.points * factor[:, None]))
    return replace(observation, camera_from_cube=fit_cube(faces, observation.edge_m), faces=tuple(faces))


@cache
def distorted_booth() -> tuple[SyntheticBooth, dict[str, float], dict[str, np.ndarray]]:
    """The synthetic booth seen through per-camera scale biases and smooth depth fields."""
    booth = make_booth()
    rng = np.random.default_rng(5)
    serials = [serial for row in booth.rows for serial in row]
    biases = {serial: 1 + rng.uniform(-SCALE_BIAS_MAX, SCALE_BIAS_MAX) for serial in serials}
    fields = {serial: _random_field(rng) for serial in serials}
    observations = tuple(_distort(o, biases[o.serial], fields[o.serial]) for o in booth.observations)
    return replace(booth, observations=observations), biases, fields


@cache
def recovered(depth_self_calibration: bool) -> tuple[CalibrationResult, GlobalRefinement]:
    booth, _, _ = distorted_booth()
    initial = calibrate_paper(booth.observations, booth.rows)
    params = RefinementParams(depth_self_calibration=depth_self_calibration, holdout_folds=0)
    details = refine_global_details(
        booth.observations, initial, params, {s: INTRINSICS for row in booth.rows for s in row}
    )
    return initial, details


def test_scale_and_field_are_recovered_in_the_same_solve() -> None:
    booth, biases, fields = distorted_booth()
    _, details = recovered(True)
    cameras = details.fit.solution.cameras

    for serial, state in cameras.items():
        correction = state.correction
        assert correction.has_field
        assert abs(correction.scale * biases[serial] - 1) < SCALE_TOLERANCE, serial
        # Where the cube was, the correction undoes the injected error.
        points = np.concatenate([o.points for o in booth.observations if o.serial == serial])
        uv = normalised_pixels(INTRINSICS, points)
        injected = biases[serial] * (1 + field_basis(uv) @ fields[serial])
        residual = correction.factors(uv) * injected - 1
        assert residual.std() < FIELD_SHAPE_TOLERANCE, serial
        assert abs(residual.mean()) < FIELD_MEAN_TOLERANCE, serial
        # Away from the cube the data say little and the prior keeps the field small.
        assert 0 < correction.field_rms < 3 * FIELD_RMS


def test_depth_self_calibration_removes_the_error_a_rigid_model_keeps() -> None:
    booth, _, _ = distorted_booth()
    initial, with_field = recovered(True)
    _, rigid = recovered(False)

    def errors(transforms: dict[str, np.ndarray]) -> GroundTruthErrors:
        return ground_truth_errors(transforms, booth.truth, booth.reference)

    field_errors = errors({s: c.T_reference_from_camera for s, c in with_field.fit.solution.cameras.items()})
    rigid_errors = errors({s: c.T_reference_from_camera for s, c in rigid.fit.solution.cameras.items()})
    paper_errors = errors(initial.transforms)

    assert field_errors.max_rotation_deg < MAX_ROTATION_DEG, field_errors
    assert field_errors.max_translation_mm < MAX_TRANSLATION_MM, field_errors
    assert rigid_errors.max_rotation_deg > 2 * field_errors.max_rotation_deg
    assert paper_errors.max_rotation_deg > 2 * field_errors.max_rotation_deg
    assert not any(c.correction.has_field for c in rigid.fit.solution.cameras.values())


def test_residuals_in_sensor_units_keep_the_scales_unbiased() -> None:
    """DESIGN.md section 6: measured in the corrected frame, the solver would lower every scale."""
    _, biases, _ = distorted_booth()
    _, rigid = recovered(False)
    errors = [state.correction.scale * biases[serial] - 1 for serial, state in rigid.fit.solution.cameras.items()]
    assert abs(np.mean(errors)) < SCALE_TOLERANCE / 2

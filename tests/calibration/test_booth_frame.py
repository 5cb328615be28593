"""The floor-aligned booth frame against the synthetic booth's truth (floor at z = 0, z up)."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from calibration.booth_frame import DESCRIPTION, BoothFrame, booth_frame
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.scene_planes import ScenePlaneParams, find_scene_planes
from calibration.transforms import invert_transform
from tests.calibration.synthetic import SyntheticBooth, make_booth, room_depth
from tests.calibration.test_depth_model import INTRINSICS

MAX_UP_ERROR_DEG = 0.1
MAX_HEIGHT_ERROR_MM = 3.0  # floor points with 3-6 mm noise, thousands of them
MAX_ORIGIN_ERROR_MM = 5.0
MAX_X_ERROR_DEG = 0.5  # the origin's few mm over the ~1.2 m to the reference camera's foot
SCALE_BIAS = 1.01  # every camera reads depth 1 % long
UNCORRECTED_HEIGHT_ERROR_MM = 10.0  # ... which lowers the floor by ~18 mm under the top row


@cache
def floor_booth(bias: float = 1.0) -> tuple[SyntheticBooth, tuple[CubeObservation, ...]]:
    """The synthetic booth with each observation carrying the enclosure's planes, recorded ``bias`` long."""
    booth = make_booth()
    rng = np.random.default_rng(11)
    exclude = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    planes = {
        serial: find_scene_planes(
            room_depth(pose, INTRINSICS, rng, lambda pixels: np.full(len(pixels), bias)),
            INTRINSICS,
            exclude,
            ScenePlaneParams(),
            rng,
        )
        for serial, pose in booth.world_from_camera.items()
    }
    return booth, tuple(replace(o, scene_planes=planes[o.serial]) for o in booth.observations)


def _intrinsics(booth: SyntheticBooth) -> dict:
    return {serial: INTRINSICS for row in booth.rows for serial in row}


def _height_errors_mm(booth: SyntheticBooth, frame: BoothFrame) -> np.ndarray:
    return np.array(
        [
            (frame.in_booth(booth.truth[serial])[2, 3] - booth.world_from_camera[serial][2, 3]) * 1000
            for serial in booth.truth
        ]
    )


def test_booth_frame_stands_on_the_floor_under_the_booth_centre() -> None:
    booth, observations = floor_booth()
    frame = booth_frame(observations, booth.truth, {}, _intrinsics(booth), booth.rows)
    world_from_reference = booth.world_from_camera[booth.reference]
    reference_from_booth = invert_transform(frame.T_booth_from_reference)

    up = world_from_reference[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(min(1.0, up @ reference_from_booth[:3, 2]))) < MAX_UP_ERROR_DEG
    assert np.abs(_height_errors_mm(booth, frame)).max() < MAX_HEIGHT_ERROR_MM
    # The synthetic pillars stand symmetric about the world origin, on the floor.
    origin_world = world_from_reference @ reference_from_booth[:, 3]
    assert np.linalg.norm(origin_world[:3]) * 1000 < MAX_ORIGIN_ERROR_MM
    foot = world_from_reference[:3, 3] * [1, 1, 0]
    x_world = world_from_reference[:3, :3] @ reference_from_booth[:3, 0]
    assert np.degrees(np.arccos(min(1.0, x_world @ foot / np.linalg.norm(foot)))) < MAX_X_ERROR_DEG
    np.testing.assert_allclose(np.linalg.det(reference_from_booth[:3, :3]), 1.0)
    # The top row alone sees the floor here; its points scatter by the depth noise.
    assert set(frame.cameras) == set(booth.rows[0]) == set(frame.camera_floor_mm)
    assert 1.0 < frame.floor_rms_mm < 8.0


def test_the_floor_is_measured_through_each_cameras_depth_correction() -> None:
    booth, observations = floor_booth(SCALE_BIAS)
    corrections = {serial: DepthCorrection(1 / SCALE_BIAS) for serial in booth.truth}
    corrected = booth_frame(observations, booth.truth, corrections, _intrinsics(booth), booth.rows)
    uncorrected = booth_frame(observations, booth.truth, {}, _intrinsics(booth), booth.rows)

    assert np.abs(_height_errors_mm(booth, corrected)).max() < MAX_HEIGHT_ERROR_MM
    assert np.abs(_height_errors_mm(booth, uncorrected)).min() > UNCORRECTED_HEIGHT_ERROR_MM


def test_booth_frame_round_trips_and_refuses_what_it_cannot_do() -> None:
    booth, observations = floor_booth()
    frame = booth_frame(observations, booth.truth, {}, _intrinsics(booth), booth.rows)
    data = frame.to_dict()
    again = BoothFrame.from_dict(data)
    np.testing.assert_allclose(again.T_booth_from_reference, frame.T_booth_from_reference)
    assert again.cameras == frame.cameras and again.camera_floor_mm == frame.camera_floor_mm
    assert data["description"] == DESCRIPTION and again.floor_rms_mm == frame.floor_rms_mm
    with pytest.raises(CalibrationError, match="T_booth_from_reference"):
        BoothFrame.from_dict({**data, "T_booth_from_reference": np.zeros((4, 4)).tolist()})

    with pytest.raises(CalibrationError, match="two rows"):
        booth_frame(observations, booth.truth, {}, _intrinsics(booth), booth.rows[:1])
    walls_only = tuple(replace(o, scene_planes=o.scene_planes if o.serial not in booth.rows[0] else ())
                       for o in observations)
    with pytest.raises(CalibrationError, match="no floor"):
        booth_frame(walls_only, booth.truth, {}, _intrinsics(booth), booth.rows)

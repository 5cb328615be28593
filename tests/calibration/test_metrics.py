"""The paper's metrics: Table 1 cube reconstruction, cube shape, Table 3 distances, ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.graph_calibration import calibrate_paper
from calibration.metrics import (
    GroupMetrics,
    ground_truth_errors,
    hausdorff_distance,
    table1_metrics,
    wasserstein_distance,
)
from calibration.transforms import make_transform
from tests.calibration.synthetic import make_booth

PERFECT_TOLERANCE = 1e-6  # mm or deg: float noise only
INJECTED_ANGLE_DEG = 1.0
INJECTED_SHIFT_M = 0.005


def values(group: GroupMetrics) -> list[float]:
    measured = [group.position_error_mm, group.angle_error_deg, group.edge_error_mm, group.plane_angle_error_deg]
    assert all(value is not None for value in measured), group
    return [float(value) for value in measured if value is not None]


def with_error(transforms: dict[str, np.ndarray], serial: str) -> dict[str, np.ndarray]:
    """The transforms with one camera turned by 1 deg and moved 5 mm."""
    bumped = dict(transforms)
    bump = make_transform(Rotation.from_euler("y", INJECTED_ANGLE_DEG, degrees=True), [INJECTED_SHIFT_M, 0.0, 0.0])
    bumped[serial] = transforms[serial] @ bump
    return bumped


def test_table1_is_zero_for_perfect_data() -> None:
    booth = make_booth(0, noise_m=0.0)
    table = table1_metrics(booth.truth, booth.observations, booth.rows)
    assert [g.name for g in table.rows] == ["Row 1", "Row 2", "Row 3"]
    assert [g.name for g in table.row_pairs] == ["Row 2-1", "Row 3-2"]
    assert table.total.name == "Total"
    for group in (*table.rows, *table.row_pairs, table.total):
        assert group.pairs > 0
        assert max(values(group)) < PERFECT_TOLERANCE


def test_table1_grows_with_an_error_on_one_camera() -> None:
    booth = make_booth(0, noise_m=0.0)
    bumped = booth.rows[1][0]
    table = table1_metrics(with_error(booth.truth, bumped), booth.observations, booth.rows)
    row1, row2, row3 = table.rows
    pair21, pair32 = table.row_pairs
    for untouched in (row1, row3):
        assert max(values(untouched)) < PERFECT_TOLERANCE
    for touched in (row2, pair21, pair32, table.total):
        assert touched.position_error_mm is not None and touched.position_error_mm > 0.5
        assert touched.angle_error_deg is not None and touched.angle_error_deg > 0.1
    assert row2.plane_angle_error_deg is not None and row2.plane_angle_error_deg > 0.05
    # The more of a group's pairs involve the bad camera, the larger its error.
    assert row2.angle_error_deg > pair21.angle_error_deg > table.total.angle_error_deg  # type: ignore[operator]


def test_table1_of_a_calibration_result_with_noise() -> None:
    booth = make_booth(0)
    result = calibrate_paper(booth.observations, booth.rows)
    table = table1_metrics(result, booth.observations, booth.rows)
    assert table == result.metrics
    total = values(table.total)
    assert 0 < total[0] < 1.0  # mm: 1 mm point noise, cube models agree to a fraction of it
    assert 0 < total[1] < 0.2  # deg
    assert total[2] < 0.5  # mm: merged cube edge against the known 250 mm
    assert total[3] < 0.1  # deg: merged planes' departure from 90


def test_table1_ignores_cameras_without_a_transform() -> None:
    booth = make_booth(0, noise_m=0.0)
    partial = {s: t for s, t in booth.truth.items() if s not in booth.rows[2]}
    table = table1_metrics(partial, booth.observations, booth.rows)
    assert table.rows[2].pairs == 0
    assert table.rows[2].position_error_mm is None
    assert table.row_pairs[1].pairs == table.rows[1].pairs


def test_hausdorff_of_a_cloud_with_itself_is_zero_and_of_a_shift_is_the_shift() -> None:
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.5, 0.5, (500, 3))
    shift = np.array([0.003, -0.004, 0.0])
    assert hausdorff_distance(cloud, cloud) == 0.0
    # Under a shift the farthest point's nearest neighbour may be another point, so it is at most the shift.
    assert hausdorff_distance(cloud, cloud + shift) == pytest.approx(0.005, rel=0.5)
    assert hausdorff_distance(cloud, cloud + shift) <= 0.005 + 1e-12
    sparse = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert hausdorff_distance(sparse, sparse + np.array([0.0, 0.0, 0.002])) == pytest.approx(0.002)


def test_hausdorff_is_symmetric() -> None:
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-0.5, 0.5, (200, 3))
    with_stray = np.vstack([cloud, [[2.0, 0.0, 0.0]]])
    assert hausdorff_distance(cloud, with_stray) == hausdorff_distance(with_stray, cloud) > 1.0


def test_wasserstein_of_a_shift_is_the_shift() -> None:
    rng = np.random.default_rng(2)
    cloud = rng.uniform(-0.5, 0.5, (400, 3))
    shift = np.array([0.0, 0.006, 0.008])
    assert wasserstein_distance(cloud, cloud) == 0.0
    assert wasserstein_distance(cloud, cloud + shift) == pytest.approx(0.01, abs=1e-9)
    assert wasserstein_distance(cloud + shift, cloud) == pytest.approx(0.01, abs=1e-9)


def test_wasserstein_subsamples_reproducibly() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(0, 0.1, (3000, 3))
    b = rng.normal(0, 0.1, (2500, 3)) + np.array([0.05, 0.0, 0.0])
    first = wasserstein_distance(a, b, max_points=300, rng=np.random.default_rng(7))
    second = wasserstein_distance(a, b, max_points=300, rng=np.random.default_rng(7))
    assert first == second
    assert first == pytest.approx(0.05, abs=0.03)  # subsampling adds a little transport of its own


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((5, 2)), np.full((4, 3), np.inf)])
def test_distances_reject_malformed_clouds(bad: np.ndarray) -> None:
    good = np.zeros((4, 3))
    with pytest.raises(CalibrationError):
        hausdorff_distance(good, bad)
    with pytest.raises(CalibrationError):
        wasserstein_distance(bad, good)


def test_ground_truth_errors_measure_rotation_and_translation() -> None:
    booth = make_booth(0)
    serial = booth.rows[2][3]
    errors = ground_truth_errors(with_error(booth.truth, serial), booth.truth)
    assert errors.camera(serial).rotation_deg == pytest.approx(INJECTED_ANGLE_DEG)
    # The bump moved the camera 5 mm along its own x axis.
    assert errors.camera(serial).translation_mm == pytest.approx(INJECTED_SHIFT_M * 1000)
    assert errors.max_rotation_deg == pytest.approx(INJECTED_ANGLE_DEG)
    assert errors.mean_rotation_deg == pytest.approx(INJECTED_ANGLE_DEG / 12)
    assert errors.max_translation_mm == pytest.approx(5.0)
    assert not errors.missing


def test_ground_truth_errors_rebase_and_list_missing_cameras() -> None:
    booth = make_booth(0)
    world = booth.world_from_camera  # truth in a world frame, not the reference's
    estimated = {s: t for s, t in booth.truth.items() if s != booth.rows[1][1]}
    errors = ground_truth_errors(estimated, world, reference=booth.reference)
    assert errors.max_rotation_deg < 1e-6
    assert errors.max_translation_mm < 1e-6
    assert errors.missing == (booth.rows[1][1],)
    with pytest.raises(CalibrationError):
        ground_truth_errors({}, world)

"""Captures keep their feature extraction beside each recording; a calibration reuses it exactly
when it was made from the same file with the same settings, and reads the recording otherwise."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from calibration.observation import CubeObservation, RejectedObservation
from cameras.capture import SummaryLevel
from cameras.observation_cache import (
    CACHE_SUFFIX,
    CachedExtraction,
    ExtractionKey,
    cache_path,
    load_extraction,
    recording_sha256,
    save_extraction,
)
from cameras.recording_set import open_recording_set
from service.pipeline import ObservationOutcome, booth_feature_params, extract_observations
from tests.cameras.test_capture import capture_twice

POSE_ATOL_M = 1e-12  # a capture extracts its burst as the file holds it: kept and re-read agree


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> Path:
    """Two captures of height 1 on four cameras, with the service's summary."""
    return capture_twice(scenario, tmp_path_factory.mktemp("kept") / "session", SummaryLevel.FACES)


def copy_without_kept_files(session: Path, out: Path) -> Path:
    shutil.copytree(session, out, ignore=shutil.ignore_patterns(f"*{CACHE_SUFFIX}"))
    return out


def extract(root: Path, **segmentation: int) -> list[ObservationOutcome]:
    recordings = open_recording_set(root)
    params = booth_feature_params(recordings.booth)
    if segmentation:
        params = dataclasses.replace(params, segmentation=dataclasses.replace(params.segmentation, **segmentation))
    return extract_observations(recordings, params, workers=2)


def reused(outcomes: Sequence[ObservationOutcome]) -> list[bool]:
    return ["kept" in outcome.timings_s for outcome in outcomes]


def assert_same_observation(kept: ObservationOutcome, fresh: ObservationOutcome) -> None:
    assert (kept.serial, kept.position) == (fresh.serial, fresh.position)
    assert isinstance(kept.result, CubeObservation) and isinstance(fresh.result, CubeObservation)
    assert kept.result.position == fresh.position
    np.testing.assert_allclose(kept.result.camera_from_cube, fresh.result.camera_from_cube, atol=POSE_ATOL_M)
    assert len(kept.result.scene_planes) == len(fresh.result.scene_planes) > 0
    for a, b in zip(kept.result.scene_planes, fresh.result.scene_planes, strict=True):
        np.testing.assert_allclose(a.normal, b.normal, atol=POSE_ATOL_M)
    assert kept.depth_intrinsics is not None and fresh.depth_intrinsics is not None
    assert kept.depth_intrinsics.width == fresh.depth_intrinsics.width
    np.testing.assert_allclose(kept.depth_intrinsics.fx, fresh.depth_intrinsics.fx, rtol=1e-6)


def test_a_calibration_uses_what_each_capture_kept_and_gets_what_reading_the_recordings_gives(
    session: Path, tmp_path: Path
) -> None:
    recordings = open_recording_set(session)
    assert recordings.recording_count == 8  # the kept files are no recordings
    assert all(cache_path(path).is_file() for files in recordings.positions.values() for path in files.values())

    kept = extract(session)
    fresh = extract(copy_without_kept_files(session, tmp_path / "bare"))

    assert all(reused(kept)) and not any(reused(fresh))
    for a, b in zip(kept, fresh, strict=True):
        assert_same_observation(a, b)


def test_other_settings_a_replaced_recording_or_a_torn_file_mean_the_recording_is_read_again(
    session: Path, tmp_path: Path
) -> None:
    assert not any(reused(extract(session, hue_min=34)))

    changed = tmp_path / "changed"
    shutil.copytree(session, changed)
    serial, other = open_recording_set(changed).booth.serials[:2]
    shutil.copyfile(changed / "h01-c2" / f"{serial}.bag", changed / "h01-c1" / f"{serial}.bag")
    torn = cache_path(changed / "h01-c1" / f"{other}.bag")
    torn.write_bytes(torn.read_bytes()[:200])

    outcomes = {(o.position, o.serial): o for o in extract(changed)}
    assert reused([outcomes["h01-c1", serial], outcomes["h01-c1", other]]) == [False, False]
    assert sum(reused(list(outcomes.values()))) == 6
    np.testing.assert_allclose(outcomes["h01-c1", serial].result.camera_from_cube,  # type: ignore[union-attr]
                               outcomes["h01-c2", serial].result.camera_from_cube, atol=POSE_ATOL_M)


def test_a_rejected_observation_is_kept_with_its_reason(session: Path, tmp_path: Path) -> None:
    recordings = open_recording_set(session)
    path = tmp_path / "213622070101.bag"
    shutil.copyfile(recordings.positions["h01-c1"]["213622070101"], path)
    key = ExtractionKey(recording_sha256(path), booth_feature_params(recordings.booth), 0.25, 1.0)

    save_extraction(path, key, CachedExtraction(RejectedObservation("213622070101", "x", "no green"), None, {}))

    loaded = load_extraction(path, key, "h01-c1")
    assert loaded is not None and loaded.depth_intrinsics is None
    assert loaded.result == RejectedObservation("213622070101", "h01-c1", "no green")
    assert load_extraction(path, dataclasses.replace(key, edge_m=0.2), "h01-c1") is None

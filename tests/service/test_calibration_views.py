"""The result view's data: point-to-model distances and the merged cloud on synthetic booths
(``calibration.model_residuals``), and how the API serves them, or says a version has none.

The same routes over a real calibration of the quick virtual booth are tested at the end of
``test_api.py``, on its calibrated service (no second calibration run).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection, normalised_pixels
from calibration.graph_calibration import calibrate_paper
from calibration.model_residuals import (
    BIN_EDGE_STEP_M,
    CameraModel,
    camera_models,
    cube_surface_distances,
    merge_cloud,
    model_residuals,
    used_observations,
)
from calibration.observation import CUBE_EDGE_M, CubeObservation
from calibration.result import CalibrationResult, OutlierObservation
from calibration.transforms import apply_transform, invert_transform, make_transform
from cameras.virtual_backend import VirtualBackend
from service.app import create_app
from service.auth import create_token
from service.calibration_views import calibration_views
from service.exports import write_text_atomically
from service.publishing import CLOUD_VIEW, RESIDUALS_VIEW, GateVerdict, Publisher, PublishError
from service.settings import load_settings
from service.store import Role, open_store
from tests.calibration.synthetic import SyntheticBooth, make_booth
from tests.service.test_publishing import make_document

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

POSITIONS = 8
EXACT_M = 1e-9  # noise-free points lie on the model to rounding
SHIFT_M = 0.002  # the known error of a perturbed camera
MOVED = "213622070203"
HOST = "testserver"
Service = tuple[TestClient, dict[str, str], dict[str, dict]]  # client, reader's headers, version 1's views
D435_DEPTH = Intrinsics(848, 480, 425.0, 425.0, 424.0, 240.0)  # a D435's depth stream at 848 x 480


def exact_result(booth: SyntheticBooth) -> CalibrationResult:
    """A calibration of ``booth`` with the true camera and cube poses (the graph method's bookkeeping)."""
    result = calibrate_paper(booth.observations, booth.rows)
    reference_from_world = invert_transform(booth.world_from_camera[booth.reference])
    cameras = tuple(replace(c, T_reference_from_camera=booth.truth[c.serial]) for c in result.cameras)
    cubes = tuple(replace(p, T_reference_from_cube=reference_from_world @ booth.world_from_cube[p.position])
                  for p in result.cube_poses)
    return replace(result, cameras=cameras, cube_poses=cubes)


def with_camera(result: CalibrationResult, serial: str, **changes: object) -> CalibrationResult:
    cameras = tuple(replace(c, **changes) if c.serial == serial else c for c in result.cameras)
    return replace(result, cameras=cameras)


@pytest.fixture(scope="module")
def booth() -> SyntheticBooth:
    return make_booth(seed=3, positions=POSITIONS, noise_m=0.0)


def test_points_exactly_on_the_cube_are_at_zero_distance_for_every_camera(booth: SyntheticBooth) -> None:
    histograms = model_residuals(booth.observations, exact_result(booth))

    assert [c.serial for c in histograms.cameras] == [s for row in booth.rows for s in row]
    for camera in histograms.cameras:
        assert camera.median_m < EXACT_M and camera.p95_m < EXACT_M
        assert camera.counts[0] == camera.points  # all in the first bin
        assert camera.observations == sum(o.serial == camera.serial for o in booth.observations)
    np.testing.assert_allclose(histograms.bin_edges_m[[0, -1]], [0.0, BIN_EDGE_STEP_M])  # the smallest range


def test_a_camera_moved_by_2_mm_reads_the_move_along_each_face_normal(booth: SyntheticBooth) -> None:
    exact = exact_result(booth)
    shift = SHIFT_M * np.array([2.0, -1.0, 2.0]) / 3.0  # 2 mm, in the reference frame
    moved = make_transform(np.eye(3), shift) @ booth.truth[MOVED]
    histograms = model_residuals(booth.observations, with_camera(exact, MOVED, T_reference_from_camera=moved))

    cameras = {c.serial: c for c in histograms.cameras}
    # A point off its face by the move is off by the move's component along the face's normal.
    expected = np.concatenate([
        np.full(len(face.points), abs(normal @ shift))
        for o in booth.observations if o.serial == MOVED
        for face, normal in zip(o.faces, (booth.truth[MOVED][:3, :3] @ face.normal for face in o.faces), strict=True)
    ])
    assert cameras[MOVED].median_m == pytest.approx(np.median(expected), abs=1e-6)
    assert cameras[MOVED].p95_m == pytest.approx(np.quantile(expected, 0.95), abs=1e-6)
    assert 0.0002 < cameras[MOVED].median_m < cameras[MOVED].p95_m <= SHIFT_M
    assert all(c.median_m < EXACT_M for serial, c in cameras.items() if serial != MOVED)


def test_faces_moved_out_by_2_mm_give_a_median_of_2_mm(booth: SyntheticBooth) -> None:
    exact = exact_result(booth)
    swollen = [
        replace(o, faces=tuple(replace(f, points=f.points + SHIFT_M * f.normal) for f in o.faces))
        if o.serial == MOVED else o
        for o in booth.observations
    ]
    camera = next(c for c in model_residuals(swollen, exact).cameras if c.serial == MOVED)

    assert camera.median_m == pytest.approx(SHIFT_M, abs=1e-6)
    assert camera.p95_m == pytest.approx(SHIFT_M, abs=1e-6)


def test_histogram_counts_sum_to_the_points_and_the_last_bin_holds_the_overflow(booth: SyntheticBooth) -> None:
    rng = np.random.default_rng(5)
    noisy = [
        replace(o, faces=tuple(replace(f, points=f.points + rng.normal(0, 0.001, f.points.shape)) for f in o.faces))
        for o in booth.observations
    ]
    far = noisy[0]
    far = replace(far, faces=(replace(far.faces[0], points=far.faces[0].points + 0.05 * far.faces[0].normal),
                              *far.faces[1:]))  # one face 50 mm off: beyond the 99th percentile
    histograms = model_residuals([far, *noisy[1:]], exact_result(booth), bins=20)

    edges = histograms.bin_edges_m
    assert len(edges) == 21 and edges[0] == 0.0 and np.all(np.diff(edges) > 0)
    assert edges[-1] == pytest.approx(np.ceil(edges[-1] / BIN_EDGE_STEP_M) * BIN_EDGE_STEP_M)
    assert edges[-1] < 0.05
    for camera in histograms.cameras:
        assert len(camera.counts) == 20 and camera.counts.sum() == camera.points
        assert camera.points == sum(len(o.points) for o in booth.observations if o.serial == camera.serial)
    first = next(c for c in histograms.cameras if c.serial == far.serial)
    assert first.counts[-1] >= len(far.faces[0].points)


def test_the_depth_scale_and_field_are_applied_before_the_comparison(booth: SyntheticBooth) -> None:
    correction = DepthCorrection(1.01, (0.002, -0.001, 0.0, 0.0015, 0.0, 0.0, 0.0, 0.0), 2, 848, 480)

    def measured(observation: CubeObservation) -> CubeObservation:  # what a camera with this depth error reports
        if observation.serial != MOVED:
            return observation
        faces = []
        for face in observation.faces:
            factors = correction.factors(normalised_pixels(D435_DEPTH, face.points))
            faces.append(replace(face, points=face.points / factors[:, None]))
        return replace(observation, faces=tuple(faces))

    observations = [measured(o) for o in booth.observations]
    exact = exact_result(booth)
    corrected = model_residuals(observations, with_camera(exact, MOVED, depth_correction=correction),
                                {MOVED: D435_DEPTH})
    uncorrected = model_residuals(observations, exact, {MOVED: D435_DEPTH})

    assert next(c for c in corrected.cameras if c.serial == MOVED).p95_m < 1e-7
    assert next(c for c in uncorrected.cameras if c.serial == MOVED).median_m > 0.005  # ~1 % of 1-2 m


def test_outliers_and_uncalibrated_cameras_are_left_out(booth: SyntheticBooth) -> None:
    exact = exact_result(booth)
    outlier = next(o for o in booth.observations if o.serial == MOVED)
    result = replace(exact, outliers=(OutlierObservation(MOVED, outlier.position, "test", 9.0, 1.0),),
                     cameras=tuple(c for c in exact.cameras if c.serial != "213622070304"))

    used = used_observations(booth.observations, result)
    histograms = model_residuals(booth.observations, result)

    assert (MOVED, outlier.position) not in {(o.serial, o.position) for o in used}
    assert all(o.serial != "213622070304" for o in used)
    assert "213622070304" not in {c.serial for c in histograms.cameras}
    moved = next(c for c in histograms.cameras if c.serial == MOVED)
    assert moved.observations == sum(o.serial == MOVED for o in booth.observations) - 1


def test_distance_to_the_cube_surface_inside_outside_and_beyond_a_corner() -> None:
    pose = make_transform(np.eye(3), [1.0, 2.0, 3.0])
    half = CUBE_EDGE_M / 2
    local = np.array([
        [0.0, 0.0, half],  # on a face
        [0.0, 0.0, half + 0.003],  # 3 mm outside a face
        [0.01, 0.02, half - 0.002],  # 2 mm inside, under a face
        [half + 0.003, half + 0.004, 0.0],  # beyond an edge: 5 mm to it
        [half + 0.002, half + 0.002, half + 0.001],  # beyond a corner: 3 mm to it
        [0.0, 0.0, 0.0],  # the centre: half an edge from every face
    ])

    distances = cube_surface_distances(apply_transform(pose, local), pose, CUBE_EDGE_M)

    np.testing.assert_allclose(distances, [0.0, 0.003, 0.002, 0.005, 0.003, half], atol=1e-12)


def test_the_merged_cloud_is_bounded_seeded_in_the_reference_frame_and_owned_by_booth_order(
    booth: SyntheticBooth,
) -> None:
    exact = exact_result(booth)
    models = camera_models(exact)
    sources = [(o.serial, o.points) for o in booth.observations]
    total = sum(len(points) for _, points in sources)

    cloud = merge_cloud([*sources, ("000000000000", np.zeros((5, 3)))], models, max_points=total // 3, seed=1)
    again = merge_cloud(sources, models, max_points=total // 3, seed=1)
    everything = merge_cloud(sources, models, max_points=total)

    assert cloud.serials == tuple(s for row in booth.rows for s in row)
    assert len(cloud.points_reference) == len(cloud.owners) == total // 3
    np.testing.assert_array_equal(cloud.points_reference, again.points_reference)
    shares = np.bincount(cloud.owners, minlength=12) / (total // 3)
    expected = np.array([sum(len(p) for s, p in sources if s == serial) for serial in cloud.serials]) / total
    np.testing.assert_allclose(shares, expected, atol=0.02)  # each camera keeps its share
    assert len(everything.points_reference) == total
    # every point of every camera lies on a true cube in the reference frame
    cubes = [p.T_reference_from_cube for p in exact.cube_poses]
    nearest = np.min([cube_surface_distances(everything.points_reference, cube, CUBE_EDGE_M) for cube in cubes], 0)
    assert nearest.max() < EXACT_M


def test_a_camera_model_corrects_depth_then_maps_into_the_reference_frame() -> None:
    pose = make_transform(np.eye(3), [0.1, 0.0, 0.0])
    model = CameraModel("s", pose, DepthCorrection(1.02))

    np.testing.assert_allclose(model.to_reference(np.array([[0.0, 0.0, 1.0]])), [[0.1, 0.0, 1.02]])


def test_the_views_as_json_have_the_shapes_the_page_reads(booth: SyntheticBooth) -> None:
    views = calibration_views(booth.observations, exact_result(booth), {})

    residuals, cloud = views[RESIDUALS_VIEW], views[CLOUD_VIEW]
    assert len(residuals["bin_edges_mm"]) == 31 and residuals["bin_edges_mm"][-1] == pytest.approx(0.5)
    assert {c["serial"] for c in residuals["cameras"]} == {s for row in booth.rows for s in row}
    assert all(len(c["counts"]) == 30 and sum(c["counts"]) == c["points"] for c in residuals["cameras"])
    assert cloud["frame"] == "reference" and cloud["units"] == "metres"
    assert len(cloud["positions"]) == len(cloud["colours"]) and all(len(p) == 3 for p in cloud["positions"])
    colours = {tuple(c) for c in cloud["colours"]}
    assert len(colours) == 12 and all(0 <= v <= 255 and isinstance(v, int) for c in colours for v in c)
    assert [c["serial"] for c in cloud["cameras"]] == [s for row in booth.rows for s in row]


# ---------------------------------------------------------------------------------------------
# The routes, on versions published by hand: with the views, without a report, with a report
# written before the views existed.


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, booth: SyntheticBooth) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("views")
    store = open_store(data / "booth.db")
    reader = {"Authorization": f"Bearer {create_token(store, Role.READER)[1]}"}
    store.close()
    app = create_app(load_settings(data_dir=data, nightly_cron="", allowed_hosts=[HOST]),
                     backend=VirtualBackend("quick", seed=11), start_worker=False)
    rng = np.random.default_rng(8)
    views = calibration_views(booth.observations, exact_result(booth), {})
    with TestClient(app) as client:
        publisher = client.app.state.context.publisher
        for report in ({"note": "with views", **views}, None, {"note": "before the views"}):
            publisher.publish(make_document(rng), origin="calibrate", verdict=GateVerdict(True, ()),
                              make_current=True, reason="test", report=report)
        yield client, reader, views


def test_the_routes_serve_a_versions_views_with_a_strong_etag_and_the_cloud_never_cached(service: Service) -> None:
    client, reader, views = service
    residuals = client.get("/api/calibrations/1/residuals", headers=reader)
    again = client.get("/api/calibrations/1/residuals", headers={**reader, "If-None-Match": residuals.headers["etag"]})
    cloud = client.get("/api/calibrations/1/cloud", headers=reader)
    report = client.get("/api/calibrations/1/report", headers=reader).json()

    assert residuals.status_code == 200 and len(residuals.json()["cameras"]) == 12
    assert residuals.headers["etag"].startswith('"') and not residuals.headers["etag"].startswith("W/")
    assert residuals.headers["cache-control"] == "no-cache"
    assert again.status_code == 304 and not again.content
    assert cloud.status_code == 200 and cloud.headers["cache-control"] == "no-store"
    assert cloud.headers["etag"] != residuals.headers["etag"]
    assert len(cloud.json()["positions"]) == len(cloud.json()["colours"]) > 0
    assert report["note"] == "with views" and RESIDUALS_VIEW not in report and CLOUD_VIEW not in report
    assert set(report["views"]) == {RESIDUALS_VIEW, CLOUD_VIEW}  # stored apart, hashed in the report
    assert cloud.json() == views[CLOUD_VIEW] and residuals.json() == views[RESIDUALS_VIEW]  # served as computed


@pytest.mark.parametrize("version", [2, 3], ids=["no report", "report before the views"])
@pytest.mark.parametrize("view", ["residuals", "cloud"])
def test_a_version_stored_without_the_views_answers_404_saying_it_predates_them(
    service: Service, version: int, view: str
) -> None:
    client, reader, _ = service
    response = client.get(f"/api/calibrations/{version}/{view}", headers=reader)
    unknown = client.get(f"/api/calibrations/99/{view}", headers=reader)

    assert response.status_code == 404 and response.headers["content-type"] == "application/problem+json"
    assert "predates" in response.json()["detail"] and f"version {version}" in response.json()["detail"]
    assert unknown.status_code == 404 and unknown.json()["detail"] == "calibration version 99 does not exist"



def test_a_failed_publish_leaves_no_view_file_and_a_damaged_one_is_refused(
    tmp_path: Path, booth: SyntheticBooth
) -> None:
    store = open_store(tmp_path / "booth.db")
    rng = np.random.default_rng(9)
    views = calibration_views(booth.observations, exact_result(booth), {})

    def full_disk_at_the_cloud(path: Path, text: str) -> None:
        if path.name.startswith(CLOUD_VIEW):
            raise OSError("No space left on device")
        write_text_atomically(path, text)

    with pytest.raises(PublishError, match="No space left"):
        Publisher(store, tmp_path / "versions", writer=full_disk_at_the_cloud).publish(
            make_document(rng), origin="calibrate", verdict=GateVerdict(True, ()), make_current=True, reason="x",
            report=views)
    assert store.versions() == [] and list((tmp_path / "versions").iterdir()) == []

    publisher = Publisher(store, tmp_path / "versions")
    publisher.publish(make_document(rng), origin="calibrate", verdict=GateVerdict(True, ()), make_current=True,
                      reason="x", report=views)
    assert sorted(p.name for p in (tmp_path / "versions").iterdir()) == [
        "cloud-v000001.json", "extrinsics-v000001.json", "report-v000001.json", "residuals-v000001.json"]
    assert publisher.view(1, RESIDUALS_VIEW).text == json.dumps(views[RESIDUALS_VIEW], separators=(",", ":"))
    (tmp_path / "versions" / "cloud-v000001.json").write_text("{}", encoding="utf-8")
    with pytest.raises(PublishError, match="does not match its recorded SHA-256"):
        publisher.view(1, CLOUD_VIEW)
    store.close()

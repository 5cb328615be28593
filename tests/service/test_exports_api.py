"""The export routes: a version's Open3D export for readers, a scan of a capture for operators only."""

from __future__ import annotations

import io
import json
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from calibration.camera_model import Distortion, Intrinsics
from calibration.transforms import random_transform
from cameras.virtual_backend import VirtualBackend
from service.app import create_app
from service.auth import create_token
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument, IntrinsicsEntry
from service.publishing import GateVerdict, Publisher
from service.settings import load_settings
from service.store import Role, open_store

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

DEPTH = Intrinsics(424, 240, 305.0, 305.5, 212.0, 119.5)
COLOR = Intrinsics(320, 180, 230.0, 230.5, 160.0, 90.0, Distortion.INVERSE_BROWN_CONRADY, (0.1, -0.2, 0.0, 0.0, 0.05))


def camera(serial: str, rng: np.random.Generator, sensors: bool) -> CameraExtrinsics:
    keys = {"depth_intrinsics": IntrinsicsEntry.of(DEPTH), "color_intrinsics": IntrinsicsEntry.of(COLOR),
            "T_color_from_depth": np.eye(4).tolist(), "depth_units_m": 0.001} if sensors else {}
    return CameraExtrinsics(serial=serial, row=1, col=int(serial[-1]), depth_scale=1.002,
                            T_reference_from_camera=random_transform(rng).tolist(), **keys)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[tuple[TestClient, dict[str, dict[str, str]]]]:
    rng = np.random.default_rng(3)
    store = open_store(tmp_path / "booth.db")
    publisher = Publisher(store, tmp_path / "versions")
    for sensors in (True, False):  # v1 carries intrinsics, v2 was made before documents did
        document = ExtrinsicsDocument(created_at="2026-12-12T03:00:00Z", reference_camera="213622070101",
                                      method="global", cameras=[camera(f"21362207010{k}", rng, sensors)
                                                                for k in (1, 2)])
        publisher.publish(document, origin="calibrate", verdict=GateVerdict(True, ()), make_current=True,
                          reason="for the export tests")
    tokens = {role: {"Authorization": f"Bearer {create_token(store, Role(role), role)[1]}"}
              for role in ("reader", "operator")}
    store.close()
    backend = VirtualBackend("quick", seed=11)
    app = create_app(load_settings(data_dir=tmp_path, nightly_cron=""), backend=backend, start_worker=False,
                     start_scheduler=False)
    with TestClient(app) as test_client:
        yield test_client, tokens


def test_a_reader_gets_a_version_s_open3d_export_as_a_zip(client: tuple[TestClient, dict]) -> None:
    http, tokens = client
    answer = http.get("/api/extrinsics/1/open3d", headers=tokens["reader"])
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-type"] == "application/zip"
    assert 'filename="booth-v1-open3d.zip"' in answer.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(answer.content)) as archive:
        manifest = json.loads(archive.read("booth-v1-open3d/cameras.json"))
        depth_map = np.load(io.BytesIO(archive.read("booth-v1-open3d/213622070101.depth_correction.npy")))
    assert [c["serial"] for c in manifest["cameras"]] == ["213622070101", "213622070102"]
    assert depth_map.shape == (240, 424) and np.allclose(depth_map, 1.002)
    assert http.get("/api/extrinsics/1/open3d").status_code == 401


def test_a_version_without_intrinsics_has_no_open3d_export_and_says_why(client: tuple[TestClient, dict]) -> None:
    http, tokens = client
    answer = http.get("/api/extrinsics/2/open3d", headers=tokens["reader"])
    assert answer.status_code == 404
    assert "213622070101" in answer.json()["detail"] and "intrinsics" in answer.json()["detail"]


def test_a_scan_is_for_operators_only(client: tuple[TestClient, dict]) -> None:
    http, tokens = client
    assert http.get("/api/calibrations/1/scan.ply", headers=tokens["reader"]).status_code == 403
    answer = http.get("/api/calibrations/1/scan.ply", headers=tokens["operator"])
    assert answer.status_code == 404 and "session" in answer.json()["detail"]
    assert http.get("/api/calibrations/1/scan.ply?position=../x", headers=tokens["operator"]).status_code == 422

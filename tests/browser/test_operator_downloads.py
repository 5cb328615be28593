"""The page's downloads (issue 17): a reader downloads a version's Open3D export and the files it
holds are what Open3D reads; an operator downloads a scan of a capture. Every download is fetched
with the bearer header and handed over as a Blob: no token in any URL, scans never cached.

Runs after the operator flow (which publishes versions on the main service); alone, it makes a
version itself through the API first.
"""

from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest
from playwright.sync_api import Page, Request, expect

from tests.browser.conftest import PageLog, Service
from tests.browser.test_operator_page import captures_of, sign_in

DOWNLOAD_TIMEOUT_MS = 180_000  # a scan reads and fuses 12 recordings in the service
JOB_TIMEOUT_S = 600.0
REQUEST_TIMEOUT_S = 300.0
POLL_S = 0.5
CAMERAS = 12
# alone, the module first captures a session and calibrates it: minutes on a loaded machine
pytestmark = pytest.mark.timeout(900)


def post(service: Service, path: str, body: dict | None = None) -> tuple[int, bytes]:
    """An operator POST that may take long (a capture on a loaded machine)."""
    data = json.dumps(body).encode() if body is not None else None
    headers = {"Authorization": f"Bearer {service.tokens['operator']}", "Content-Type": "application/json"}
    request = urllib.request.Request(service.url + path, data=data, method="POST", headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=REQUEST_TIMEOUT_S) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        with error:
            return error.code, error.read()


def a_version(service: Service) -> int:
    """The service's newest version, calibrating one (paper method) from a new session if there is none."""
    history = service.json("/api/extrinsics/history", "reader")["data"]
    if history:
        return history[0]["version"]
    status, body = post(service, "/api/sessions")
    assert status == 201, body
    session = json.loads(body)["id"]
    for height in captures_of(service.recordings):
        status, body = post(service, f"/api/sessions/{session}/captures", {"height": height})
        assert status == 201, body
    status, body = post(service, f"/api/sessions/{session}/calibrate", {"method": "paper"})
    assert status == 202, body
    job = json.loads(body)["job_id"]
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while service.json(f"/api/jobs/{job}")["status"] not in ("succeeded", "failed"):
        assert time.monotonic() < deadline, "the calibration job did not finish"
        time.sleep(POLL_S)
    return service.json("/api/extrinsics/history", "reader")["data"][0]["version"]


@pytest.fixture(scope="module")
def version(downloads_service: Service) -> int:
    return a_version(downloads_service)


def watch_requests(page: Page) -> list[Request]:
    seen: list[Request] = []
    page.on("request", seen.append)
    return seen


def test_a_reader_downloads_the_open3d_export_with_the_token_in_a_header_only(
    downloads_service: Service, page: Page, page_log: PageLog, version: int, tmp_path: Path
) -> None:
    requests = watch_requests(page)
    sign_in(page, downloads_service, "reader", "#history")
    section = page.locator("#downloads")
    expect(section).to_be_visible()
    expect(section.locator("[data-download='ply']")).to_have_count(0)  # captures are operators' only
    page.select_option("#downloads-version", str(version))

    with page.expect_download(timeout=DOWNLOAD_TIMEOUT_MS) as download:
        page.locator("#downloads [data-download='open3d']").click()
    saved = tmp_path / download.value.suggested_filename
    download.value.save_as(saved)

    assert saved.name == f"booth-v{version}-open3d.zip"
    with zipfile.ZipFile(io.BytesIO(saved.read_bytes())) as archive:
        names = archive.namelist()
        manifest = json.loads(archive.read(f"booth-v{version}-open3d/cameras.json"))
    assert len(manifest["cameras"]) == CAMERAS
    assert sum(name.endswith(".depth_correction.npy") for name in names) == CAMERAS
    export = [r for r in requests if r.url.endswith(f"/api/extrinsics/{version}/open3d")]
    assert export and export[0].headers.get("authorization") == f"Bearer {downloads_service.tokens['reader']}"
    token = downloads_service.tokens["reader"]
    assert not [r.url for r in requests if token in r.url], "a token appeared in a URL"
    expect(page.locator("#history-message")).to_contain_text(saved.name)
    assert not page_log.noise()


def test_an_operator_downloads_a_scan_that_is_never_cached(
    downloads_service: Service, page: Page, page_log: PageLog, version: int, tmp_path: Path
) -> None:
    sign_in(page, downloads_service, "operator", "#history")
    page.select_option("#downloads-version", str(version))
    with page.expect_response(lambda r: "/scan.ply" in r.url, timeout=DOWNLOAD_TIMEOUT_MS) as answer, \
            page.expect_download(timeout=DOWNLOAD_TIMEOUT_MS) as download:
        page.locator("#downloads [data-download='ply']").click()
    saved = tmp_path / "scan.ply"
    download.value.save_as(saved)

    assert answer.value.status == 200 and answer.value.headers["cache-control"] == "no-store"
    head = saved.read_bytes()[:400]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n") and b"property uchar red" in head
    vertices = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    assert vertices > 10_000
    assert not page_log.noise()

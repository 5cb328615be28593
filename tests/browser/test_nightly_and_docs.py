"""The History view's nightly drift (each camera's drift and its trend across nights), and the API
documentation at /docs, which loads without any request leaving the machine."""

from __future__ import annotations

import json

from playwright.sync_api import Page, Request, expect

from service.store import Store
from tests.browser.conftest import PageLog, Service, save_screenshot
from tests.browser.test_operator_page import sign_in

NIGHTS_MM = (0.3, 0.4, 6.0)  # one camera's drift on three nights: bumped on the last one
THRESHOLDS = {"mm": 5.0, "deg": 0.5}


def test_the_nightly_view_shows_each_cameras_drift_and_its_trend(page: Page, broken_service: Service,
                                                                 page_log: PageLog) -> None:
    status, _, body = broken_service.request("/api/booth", "operator")
    assert status == 200
    serials = [serial for row in json.loads(body)["rows"] for serial in row]
    bumped = serials[5]
    store = Store(broken_service.data / "booth.db")
    try:
        for night, mm in enumerate(NIGHTS_MM, start=1):
            slot = f"2026-12-{night:02d}T03:00"
            assert store.claim_night(slot)
            drift = [{"serial": s, "mm": mm if s == bumped else 0.2, "deg": 0.6 if s == bumped and mm > 5 else 0.03,
                      "captures": 1, "note": ""} for s in serials]
            store.update_night(slot, status="succeeded", action="none", reason="test night",
                               details={"drift": drift, "thresholds": THRESHOLDS}, finished_at=slot + ":30Z")
    finally:
        store.close()

    sign_in(page, broken_service, "operator")
    page.click("#views-nav a[data-view='history']")
    rows = page.locator("#drift-table tbody tr")
    expect(rows).to_have_count(len(serials))
    row = page.locator(f"#drift-table tbody tr[data-serial='{bumped}']")
    expect(row).to_have_class("drifted")
    expect(row).to_contain_text("6.00")
    expect(row.locator("circle")).to_have_count(len(NIGHTS_MM))
    expect(row.locator("circle.drift-over")).to_have_count(1)  # only the last night is beyond 5 mm
    expect(page.locator("#drift-table tr.drifted")).to_have_count(1)
    expect(page.locator("#drift h4")).to_contain_text("last 3 nights")
    save_screenshot(page, "nightly-drift", full_page=True)
    assert page_log.errors == []


def test_docs_load_with_no_request_leaving_the_machine(page: Page, main_service: Service) -> None:
    requested: list[str] = []
    page.on("request", lambda request: requested.append(request.url))
    failed: list[Request] = []
    page.on("requestfailed", failed.append)

    page.goto(f"{main_service.url}/docs")
    expect(page.locator(".opblock").first).to_be_visible(timeout=30_000)
    expect(page.locator(".opblock-summary-path", has_text="/api/extrinsics").first).to_be_visible()

    assert requested and all(url.startswith(main_service.url) for url in requested), requested
    assert failed == []

"""The operator page in a real headless Chromium against ``booth serve`` on the quick virtual booth.

The operator flow goes from an empty session through every capture of the quick booth (4 heights x
2 captures) to a published calibration; a camera whose recording is missing or corrupt shows its
error; a reader token sees but cannot act; without a token only the sign-in form shows. Figures
the issue asks for (first load, preview refresh rate, API latency while previews run) are measured
here and printed at the end of the run.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from tests.browser.conftest import (
    CORRUPT,
    METRICS,
    MISSING,
    VIEWPORT,
    PageLog,
    Service,
    record_metric,
    save_element_screenshot,
    save_screenshot,
)

sync_api = pytest.importorskip(
    "playwright.sync_api",
    reason="Playwright for Python is not installed: `.venv/bin/pip install playwright` (never `playwright install`)",
)
expect = sync_api.expect

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page, Response

CAMERAS = 12
PROTOCOL_CAPTURES = 4  # the checklist's captures per height (the paper's protocol)
CALIBRATION_TIMEOUT_MS = 150_000
CAPTURE_TIMEOUT_MS = 30_000
CHECK_TIMEOUT_MS = 60_000  # a capture's cube check, after its answer (the first also starts the workers)
PREVIEW_WINDOW_S = 4.0  # how long the preview refresh rate is measured
IDLE_WINDOW_S = 1.5  # API latency with the previews stopped, for comparison
LATENCY_SAMPLE_S = 0.1
FIRST_LOAD_BUDGET_MS = 1000.0  # issue 8: first load under 1 s on loopback with the 12 previews
MIN_PREVIEW_HZ = 1.0  # issue 8: every camera's preview refreshes at least once per second
API_P95_BUDGET_MS = 500.0  # a blocked event loop would show here; typical figures are logged
FIRST_LOADS = 2  # the first load is measured this many times (fresh browser each); the best one is judged
HISTOGRAM_BINS = 30  # bars per camera's histogram (calibration.model_residuals.DEFAULT_BINS)
STRICT_ENV = "BOOTH_BROWSER_STRICT"  # =1: judge the timing budgets (default: log them)


def serial_place(serial: str) -> tuple[int, int]:
    """Row and pillar of a virtual-booth serial ``21362207RRCC``."""
    return int(serial[-4:-2]), int(serial[-2:])


def captures_of(recordings: Path) -> list[int]:
    """The height of every position of a recording set, in capture order (h01-c1, h01-c2, h02-c1...)."""
    return [int(p.name[1:3]) for p in sorted(recordings.iterdir()) if p.is_dir() and p.name.startswith("h")]


def sign_in(page: Page, service: Service, role: str, hash_: str = "") -> None:
    page.goto(f"{service.url}/{hash_}")
    page.fill("#signin-token", service.tokens[role])
    page.click("#signin-form button[type=submit]")
    expect(page.locator("#views-nav")).to_be_visible()


def capture(page: Page, height: int, count: int) -> None:
    """Click "capture height N" and wait until its count says ``count`` captures."""
    button = page.locator(f".capture-button[data-height='{height}']")
    button.click()
    expect(page.locator(f"#count-h{height}")).to_have_text(f"{count} of {PROTOCOL_CAPTURES} captured",
                                                          timeout=CAPTURE_TIMEOUT_MS)
    expect(button).to_be_enabled()


def tile_states(page: Page) -> dict[str, str]:
    return page.eval_on_selector_all(".tile[data-serial]", "ts => Object.fromEntries(ts.map(t => [t.dataset.serial, "
                                     "t.dataset.state]))")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def sample_api(service: Service, session_id: int, duration_s: float) -> list[float]:
    """Latency (ms) of an authenticated API read, sampled every LATENCY_SAMPLE_S for ``duration_s``."""
    latencies = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        started = time.perf_counter()
        status, _, _ = service.request(f"/api/sessions/{session_id}", "operator")
        latencies.append(1000 * (time.perf_counter() - started))
        assert status == 200
        time.sleep(LATENCY_SAMPLE_S)
    return latencies


PREVIEW_TIMES_JS = """() => {
  const times = {};
  for (const entry of performance.getEntriesByType("resource")) {
    const match = entry.name.match(/\\/api\\/cameras\\/(\\d+)\\/preview/);
    if (match) (times[match[1]] ??= []).push(entry.responseEnd);
  }
  return times;
}"""


def measure_previews(page: Page, service: Service, session_id: int) -> None:
    """Preview refresh rate per camera, and API latency with and without the previews running.

    Leaves the page on the history view (previews stopped).
    """
    page.evaluate("() => { performance.setResourceTimingBufferSize(10000); performance.clearResourceTimings(); }")
    busy = sample_api(service, session_id, PREVIEW_WINDOW_S)
    times: dict[str, list[float]] = page.evaluate(PREVIEW_TIMES_JS)
    assert len(times) == CAMERAS, f"previews of {len(times)} cameras were fetched: {sorted(times)}"
    rates = {}
    gaps = {}
    for serial, stamps in times.items():
        assert len(stamps) >= 2, f"camera {serial}: {len(stamps)} previews in {PREVIEW_WINDOW_S} s"
        rates[serial] = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000)
        gaps[serial] = max(b - a for a, b in itertools.pairwise(stamps))
    page.click("#views-nav a[data-view='history']")  # the booth view is off screen: previews stop
    page.wait_for_timeout(500)
    idle = sample_api(service, session_id, IDLE_WINDOW_S)
    slowest = min(rates, key=rates.__getitem__)
    record_metric("preview refresh (Hz per camera, min / median)",
                  f"{rates[slowest]:.2f} ({slowest}) / {statistics.median(rates.values()):.2f}")
    record_metric("preview longest gap between two images of one camera (ms)", f"{max(gaps.values()):.0f}")
    record_metric("previews fetched per second, all cameras",
                  f"{sum(len(s) for s in times.values()) / PREVIEW_WINDOW_S:.1f}")
    record_metric("API GET /api/sessions/{id} while previews run (ms, p50 / p95 / max)",
                  f"{statistics.median(busy):.1f} / {percentile(busy, 0.95):.1f} / {max(busy):.1f}")
    record_metric("API GET /api/sessions/{id} with previews stopped (ms, p50 / p95 / max)",
                  f"{statistics.median(idle):.1f} / {percentile(idle, 0.95):.1f} / {max(idle):.1f}")
    record_metric("load average during the measurement (1 min, cores)", f"{os.getloadavg()[0]:.1f}, {os.cpu_count()}")
    check_budget(rates[slowest] >= MIN_PREVIEW_HZ, f"camera {slowest} refreshed at {rates[slowest]:.2f} Hz")
    check_budget(percentile(busy, 0.95) < API_P95_BUDGET_MS, f"API p95 {percentile(busy, 0.95):.0f} ms while "
                 "previews run")


def first_load(browser: Browser, service: Service, session_id: int) -> dict[str, float]:
    """A fresh browser (cold cache), already signed in: navigation start to all 12 previews on screen (ms)."""
    context = browser.new_context(viewport=VIEWPORT, service_workers="block")
    try:
        context.add_init_script(
            f"sessionStorage.setItem('booth.token', {json.dumps(service.tokens['operator'])});"
            f"sessionStorage.setItem('booth.session', '{session_id}');")
        page = context.new_page()
        page.goto(f"{service.url}/#booth")
        page.wait_for_function("() => performance.getEntriesByName('booth:previews-shown').length > 0",
                               timeout=10_000)
        return page.evaluate("""() => ({
          shown: performance.getEntriesByName('booth:previews-shown')[0].startTime,
          dom: performance.getEntriesByType('navigation')[0].domContentLoadedEventEnd,
        })""")
    finally:
        context.close()


def measure_first_load(browser: Browser, service: Service, session_id: int) -> float:
    """The best of FIRST_LOADS first loads (ms), all of them logged."""
    loads = [first_load(browser, service, session_id) for _ in range(FIRST_LOADS)]
    record_metric("first load, navigation to all 12 previews shown (ms, each)",
                  " / ".join(f"{load['shown']:.0f}" for load in loads))
    record_metric("first load, DOMContentLoaded (ms, each)", " / ".join(f"{load['dom']:.0f}" for load in loads))
    record_metric("load average at the first load (1 min, cores)", f"{os.getloadavg()[0]:.1f}, {os.cpu_count()}")
    return min(load["shown"] for load in loads)


class Steps:
    """Wall time of the flow's steps, for the log."""

    def __init__(self) -> None:
        self.last = time.monotonic()
        self.times: list[tuple[str, float]] = []

    def done(self, name: str) -> None:
        now = time.monotonic()
        self.times.append((name, now - self.last))
        self.last = now

    def summary(self) -> str:
        return ", ".join(f"{name} {seconds:.1f}" for name, seconds in self.times)


def check_budget(ok: bool, message: str) -> None:
    """Judge a timing budget only when asked (``BOOTH_BROWSER_STRICT=1``, on a quiet machine): the
    default suite runs on shared, loaded CI machines, where a figure is logged, never asserted."""
    if os.environ.get(STRICT_ENV, "") == "1":
        assert ok, message
    elif not ok:
        judged = [name for name in METRICS if name.startswith("budget not judged")]
        record_metric(f"budget not judged ({len(judged) + 1})", f"{message} (set {STRICT_ENV}=1 to judge it)")


def canvas_drawn(page: Page, selector: str) -> int:
    """How many pixels of a canvas are not transparent."""
    return page.eval_on_selector(selector, """c => {
      const data = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      let drawn = 0;
      for (let i = 3; i < data.length; i += 4) if (data[i]) drawn++;
      return drawn;
    }""")


def cloud_colours(page: Page, selector: str) -> set[str]:
    """The cloud's per-camera colours (the service's palette, "r,g,b") a canvas shows."""
    return set(page.eval_on_selector(selector, """async c => {
      const token = sessionStorage.getItem('booth.token');
      const version = document.querySelector('#result-title').textContent.match(/Version (\\d+)/)[1];
      const cloud = await (await fetch(`/api/calibrations/${version}/cloud`,
        {headers: {Authorization: `Bearer ${token}`}, cache: 'no-store'})).json();
      const wanted = new Set(cloud.cameras.map(k => k.colour.join(',')));
      const copy = document.createElement('canvas');  // read a copy: the view's own canvas is read once
      copy.width = c.width;
      copy.height = c.height;
      const g = copy.getContext('2d', {willReadFrequently: true});
      g.drawImage(c, 0, 0);
      const data = g.getImageData(0, 0, c.width, c.height).data;
      const seen = new Set();
      for (let i = 0; i < data.length; i += 4) {
        const key = `${data[i]},${data[i + 1]},${data[i + 2]}`;
        if (data[i + 3] === 255 && wanted.has(key)) seen.add(key);
      }
      return [...seen];
    }"""))


# ---------------------------------------------------------------------------------------------


def test_without_a_token_only_the_sign_in_page_shows(main_service: Service, page: Page, page_log: PageLog) -> None:
    requests: list[str] = []
    page.on("request", lambda request: requests.append(request.url))
    page.goto(f"{main_service.url}/#booth")
    expect(page.locator("#signin")).to_be_visible()
    for hidden in ("#views-nav", "#view-booth", "#view-calibration", "#view-history", "#topbar-user"):
        expect(page.locator(hidden)).to_be_hidden()
    assert not [url for url in requests if "/api/" in url], "the page asked the API for something before sign-in"
    assert page.locator("#booth-grid .tile").count() == 0

    page.fill("#signin-token", "booth_000000000000_not-a-token")
    page.click("#signin-form button[type=submit]")
    expect(page.locator("#signin-error")).to_contain_text("unknown or revoked")
    expect(page.locator("#views-nav")).to_be_hidden()
    assert page.evaluate("sessionStorage.getItem('booth.token')") is None
    save_screenshot(page, "signin", readme=True)

    page.fill("#signin-token", main_service.tokens["operator"])
    page.click("#signin-form button[type=submit]")
    expect(page.locator("#views-nav")).to_be_visible()
    page.click("#sign-out")
    expect(page.locator("#signin")).to_be_visible()
    expect(page.locator("#view-booth")).to_be_hidden()
    assert page.locator("#booth-grid img[src]").count() == 0, "an image stayed on the page after sign-out"
    assert page.evaluate("sessionStorage.getItem('booth.token')") is None
    assert page_log.errors == []


def test_operator_flow_from_an_empty_session_to_a_published_calibration(
    main_service: Service, browser: Browser, page: Page, page_log: PageLog
) -> None:
    previews: list[Response] = []
    urls: list[str] = []
    page.on("response", lambda response: previews.append(response) if "/preview" in response.url else None)
    page.on("request", lambda request: urls.append(request.url))
    steps = Steps()
    sign_in(page, main_service, "operator", "#booth")

    # the booth: 12 tiles, rows top to bottom, pillars left to right; nothing captured yet
    expect(page.locator(".tile[data-serial]")).to_have_count(CAMERAS)
    boxes = {serial: page.locator(f"#tile-{serial}").bounding_box() for serial in tile_states(page)}
    for a, box_a in boxes.items():
        for b, box_b in boxes.items():
            (row_a, col_a), (row_b, col_b) = serial_place(a), serial_place(b)
            if row_a < row_b:
                assert box_a["y"] < box_b["y"], f"{a} (row {row_a}) is not above {b} (row {row_b})"
            if row_a == row_b and col_a < col_b:
                assert box_a["x"] < box_b["x"], f"{a} (pillar {col_a}) is not left of {b} (pillar {col_b})"
    # each tile waits for its first preview or shows what it saw; none failed or is disconnected
    assert set(tile_states(page).values()) <= {"waiting", "faces", "partial", "nocube"}

    # an empty session: calibrate is disabled until the cameras are linked
    page.click("#start-session")
    expect(page.locator("#calibrate")).to_be_disabled()
    expect(page.locator("#checklist td.done")).to_have_count(0)
    positions = captures_of(main_service.recordings)
    first_pass = sorted(set(positions))  # capture 1 of every height, then capture 2 of every height
    second_pass = [height for height in first_pass if positions.count(height) > 1]
    for height in first_pass:
        capture(page, height, 1)
        summary = page.locator(".capture").first.locator("summary")
        expect(summary).to_contain_text(f"h{height:02d}-c1")
        if height == first_pass[0]:  # the cube check follows the answer (the first also starts its workers)
            expect(summary).to_contain_text("checking the cube's faces")
            save_screenshot(page, "capture-checking")
            expect(summary).to_contain_text(f"{CAMERAS} of {CAMERAS} cameras saw the cube's 3 faces",
                                            timeout=CHECK_TIMEOUT_MS)
            page.wait_for_function("() => [...document.querySelectorAll('.tile[data-serial]')]"
                                   ".every(t => t.dataset.state === 'faces' && t.querySelector('img').src)")
            expect(page.locator("#calibrate")).to_be_enabled()
            expect(page.locator("#graph-status")).to_contain_text(f"{CAMERAS} of {CAMERAS} cameras are linked")
    steps.done(f"capture {len(first_pass)} heights")
    session_id = int(page.evaluate("sessionStorage.getItem('booth.session')"))

    # previews: private (Bearer header, never cached, shown from blob: URLs), refreshed at >= 1 Hz
    sources = page.eval_on_selector_all("#booth-grid img", "imgs => imgs.map(i => i.src)")
    assert len(sources) == CAMERAS and all(src.startswith("blob:") for src in sources), sources
    measure_previews(page, main_service, session_id)
    assert previews, "no preview was fetched"
    for response in previews:
        assert response.headers.get("cache-control") == "no-store", response.url
    first_load_ms = measure_first_load(browser, main_service, session_id)  # this page's previews are stopped
    steps.done("measure previews and first load")

    # calibrate with the paper's method: live progress with the stage, then the first version is current
    page.click("#views-nav a[data-view='booth']")
    page.select_option("#calibrate-method", "paper")
    page.click("#calibrate")
    expect(page).to_have_url(f"{main_service.url}/#calibration")
    expect(page.locator("#job-stage")).to_contain_text("Finding the cube", timeout=60_000)
    expect(page.locator("#job progress")).to_be_visible()
    expect(page.locator("#job-cancel")).to_be_enabled()
    save_screenshot(page, "calibration-progress", readme=True)
    expect(page.locator("#result-title")).to_contain_text("Version 1", timeout=CALIBRATION_TIMEOUT_MS)
    expect(page.locator("#decision-state")).to_contain_text("is the calibration in use")
    expect(page.locator("#current-version")).to_have_text("in use: v1")
    steps.done("calibrate (paper)")

    # the second capture of every height, then the global method: stored but not in use (auto_publish off)
    page.click("#views-nav a[data-view='booth']")
    for height in second_pass:
        capture(page, height, 2)
    expect(page.locator(".capture")).to_have_count(len(positions))
    expect(page.locator("#checklist td.done, #checklist td.partial")).to_have_count(len(positions))
    page.wait_for_timeout(1000)  # every tile shows its latest image
    save_screenshot(page, "booth", readme=True)
    steps.done(f"capture {len(second_pass)} more")
    page.select_option("#calibrate-method", "global")
    page.click("#calibrate")
    expect(page.locator("#job-status")).to_be_visible()
    expect(page.locator("#result-title")).to_contain_text("Version 2", timeout=CALIBRATION_TIMEOUT_MS)
    steps.done("calibrate (global)")
    expect(page.locator("#decision-state")).to_contain_text("stored but not in use")
    expect(page.locator("#camera-results tbody tr")).to_have_count(CAMERAS)
    expect(page.locator("#camera-results")).to_contain_text("Change vs version 1")
    expect(page.locator("#metrics")).to_contain_text("Total")
    expect(page.locator("#verdict")).to_be_visible()
    verdicts = page.eval_on_selector_all("#camera-results tbody tr", "rows => rows.map(r => r.className)")
    assert all(v in {"verdict-row-ok", "verdict-row-weak", "verdict-row-failed"} for v in verdicts), verdicts
    # the point-to-model distance histograms (one per camera) and the merged cube cloud, from the service
    expect(page.locator("#histograms figure")).to_have_count(CAMERAS)
    expect(page.locator("#histograms-missing")).to_have_count(0)
    expect(page.locator("#histograms svg").first).to_have_attribute("aria-label", re.compile(r"median \d+\.\d\d mm"))
    assert page.locator("#histograms rect.histogram-bar").count() == CAMERAS * HISTOGRAM_BINS
    page.locator("#histograms").scroll_into_view_if_needed()
    save_screenshot(page, "result-histograms", readme=True)
    page.locator("#pose-view").scroll_into_view_if_needed()
    page.wait_for_timeout(300)
    assert canvas_drawn(page, "#pose-view") > 0, "the 3D view drew nothing"
    seen = cloud_colours(page, "#pose-view")
    expect(page.locator("#cloud-legend li")).to_have_count(CAMERAS)
    page.locator("#pose-view").focus()
    before = page.eval_on_selector("#pose-view", "c => c.toDataURL()")
    page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(200)
    assert page.eval_on_selector("#pose-view", "c => c.toDataURL()") != before, "arrow keys did not orbit"
    # every camera's colour, from one side or the other (from one, a camera's points can lie behind others')
    for _ in range(3):
        page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(200)
    seen |= cloud_colours(page, "#pose-view")
    assert len(seen) == CAMERAS, f"the 3D view shows {len(seen)} of the {CAMERAS} cameras' colours"
    save_element_screenshot(page.locator("#pose-view"), "pose-view")
    page.evaluate("window.scrollTo(0, 0)")
    save_screenshot(page, "result", readme=True)
    if page.locator(".verdict-row-weak, .verdict-row-failed").count():
        # a camera the held-out check could not prove within the target: publishing asks to confirm
        expect(page.locator("#publish")).to_be_disabled()
        page.check("#confirm-risky")
    page.click("#publish")
    expect(page.locator("#decision")).to_contain_text("Version 2 is now the calibration in use")
    expect(page.locator("#current-version")).to_have_text("in use: v2")
    status, headers, _ = main_service.request("/api/extrinsics", "reader")
    assert status == 200 and headers["x-calibration-version"] == "2"
    steps.done("result view, publish")

    # a third calibration, cancelled: nothing is published
    page.click("#views-nav a[data-view='booth']")
    page.select_option("#calibrate-method", "paper")
    page.click("#calibrate")
    page.click("#job-cancel")
    expect(page.locator("#job-status")).to_have_text("cancelled", timeout=60_000)
    expect(page.locator("#job-cancelled")).to_be_visible()
    jobs = main_service.json("/api/jobs")["data"]
    assert max(jobs, key=lambda job: job["id"])["status"] == "cancelled"
    steps.done("calibrate and cancel")

    # history: both versions, their diff, rollback to version 1, and a nightly run (the parked cube's
    # height has no capture left in the recorded booth, so the night fails and says why)
    status, _, _ = main_service.request("/api/nightly/run", "operator", method="POST")
    assert status == 202
    page.click("#views-nav a[data-view='history']")
    expect(page.locator("#nightly tbody tr")).to_have_count(1)
    expect(page.locator("#nightly")).to_contain_text("the parked cube could not be captured")
    expect(page.locator("#versions tbody tr")).to_have_count(2)
    expect(page.locator("#versions tr[data-version='2']")).to_contain_text("current")
    page.select_option("#diff-a", "1")
    page.select_option("#diff-b", "2")
    page.click("#diff-run")
    expect(page.locator("#diff tbody tr")).to_have_count(CAMERAS, timeout=60_000)  # both clouds rebuilt
    page.click("[data-activate='1']")
    expect(page.locator("#history-message")).to_contain_text("Version 1 is now the calibration in use")
    expect(page.locator("#current-version")).to_have_text("in use: v1")
    expect(page.locator("#versions tr[data-version='1']")).to_contain_text("current")
    page.evaluate("window.scrollTo(0, 0)")
    save_screenshot(page, "history", readme=True)
    steps.done("history, diff, rollback")
    record_metric("operator flow steps (s)", steps.summary())

    token = main_service.tokens["operator"]
    assert not [url for url in urls if token in url], "the token went into a URL"
    assert page_log.noise() == [], page_log.noise()
    check_budget(first_load_ms < FIRST_LOAD_BUDGET_MS, f"first load took {first_load_ms:.0f} ms "
                 f"(budget {FIRST_LOAD_BUDGET_MS:.0f} ms)")


def test_a_camera_that_fails_shows_its_error(broken_service: Service, page: Page, page_log: PageLog) -> None:
    sign_in(page, broken_service, "operator", "#booth")
    page.click("#start-session")
    capture(page, 1, 1)
    missing, corrupt = MISSING[1], CORRUPT[1]
    summary = page.locator(".capture[data-position='h01-c1'] summary")
    expect(summary).to_contain_text(f"{CAMERAS - 2} of {CAMERAS} cameras saw the cube's 3 faces",
                                    timeout=CHECK_TIMEOUT_MS)
    expect(summary).to_contain_text(f"missed: {missing}, {corrupt}")
    reasons = page.locator(".capture[data-position='h01-c1'] .missed")
    expect(reasons).to_contain_text("holds no recording of it")
    expect(reasons).to_contain_text("cannot be opened")
    for serial, why in ((missing, "holds no recording of it"), (corrupt, "cannot be opened")):
        tile = page.locator(f"#tile-{serial}")
        expect(tile).to_have_attribute("data-state", "error")
        expect(tile.locator(".tile-state")).to_contain_text("Error")
        expect(tile.locator(".tile-reason")).to_contain_text(why)
    page.wait_for_function(f"""() => [...document.querySelectorAll('.tile[data-serial]')]
        .filter(t => !['{missing}', '{corrupt}'].includes(t.dataset.serial))
        .every(t => t.dataset.state === 'faces' && t.querySelector('img').src.startsWith('blob:'))""")
    states = tile_states(page)
    assert sorted(s for s, state in states.items() if state == "error") == sorted([missing, corrupt])
    save_screenshot(page, "camera-error", readme=True)
    assert page_log.noise() == [], page_log.noise()


def test_a_reader_token_sees_but_cannot_act(main_service: Service, page: Page, page_log: PageLog) -> None:
    sign_in(page, main_service, "reader")
    expect(page).to_have_url(f"{main_service.url}/#calibration")
    expect(page.locator("#role-badge")).to_have_text("reader (view only)")
    expect(page.locator("#view-calibration")).to_be_visible()

    page.click("#views-nav a[data-view='booth']")
    expect(page.locator("#booth-notice")).to_contain_text("need an operator token")
    expect(page.locator("#session-body")).to_contain_text("need an operator token")
    for control in ("#start-session", ".capture-button", "#calibrate", "#booth-grid img"):
        expect(page.locator(control)).to_have_count(0)

    page.click("#views-nav a[data-view='history']")
    expect(page.locator("#history-title")).to_be_visible()
    expect(page.locator("[data-activate]")).to_have_count(0)
    expect(page.locator("#publish, #revert, #job-cancel")).to_have_count(0)
    answer: dict[str, Any] = page.evaluate("""async token => {
      const r = await fetch('/api/sessions', {method: 'POST', headers: {Authorization: `Bearer ${token}`}});
      return {status: r.status};
    }""", main_service.tokens["reader"])
    assert answer["status"] == 403, "the service let a reader start a session"
    assert page_log.errors == []


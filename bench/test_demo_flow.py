"""Issue 7's flow bound: the demo flow (24 captures from recordings, calibrate, publish) finishes in
under 2 minutes (run: pytest bench/test_demo_flow.py -m bench -s).

It is the demo exactly as a user starts it: `booth demo --data DIR` in its own process, over the
standard virtual booth's recordings (DIR/recordings; the bench's rendered set is linked there so
it is not rendered again), driven over HTTP as the operator page drives it: a session, capture
height 1..6 four times each, calibrate with the default method, wait for the job, and the new
version is current. The clock starts at the first request, with the service up.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench.conftest import record
from bench.test_api_load import free_port

pytestmark = pytest.mark.bench

FLOW_BUDGET_S = 120.0
HEIGHTS = 6
CAPTURES_PER_HEIGHT = 4
CAMERAS = 12
STARTUP_TIMEOUT_S = 120.0
JOB_TIMEOUT_S = 600.0
TOKEN_LINE = re.compile(r"demo operator token \(Authorization: Bearer \.\.\.\): (\S+)")


@pytest.fixture
def demo(standard_set: Path, tmp_path: Path) -> Iterator[tuple[str, str]]:
    """(base URL, operator token) of a running `booth demo`."""
    data = tmp_path / "demo-data"
    data.mkdir()
    (data / "recordings").symlink_to(standard_set.resolve(), target_is_directory=True)
    port = free_port()
    environment = {**os.environ, "BOOTH_PORT": str(port)}
    booth = Path(sys.executable).with_name("booth")
    process = subprocess.Popen([str(booth), "demo", "--data", str(data)], env=environment, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        token = _wait_for_token(process)
        base = f"http://127.0.0.1:{port}"
        _wait_for_health(base)
        yield base, token
    finally:
        process.terminate()
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        process.stdout.close()


def _wait_for_token(process: subprocess.Popen[str]) -> str:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    seen = []
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        seen.append(line)
        if match := TOKEN_LINE.search(line):
            return match.group(1)
    raise AssertionError(f"booth demo printed no token: {''.join(seen)}")


def _wait_for_health(base: str) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/api/health", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{base}: the demo service did not answer /api/health")


@pytest.mark.timeout(JOB_TIMEOUT_S + 600)
def test_the_demo_flow_captures_calibrates_and_publishes_in_under_two_minutes(demo: tuple[str, str]) -> None:
    base, token = demo
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=120) as client:
        figures = _run_flow(client)
    record("demo_flow", figures)
    assert figures["flow_s"] <= FLOW_BUDGET_S


def _run_flow(client: httpx.Client) -> dict[str, object]:
    """The flow's figures (s); asserts each step answers as the page expects."""
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    session = client.post("/api/sessions", json={"name": "bench"}).json()["id"]
    capture_s = []
    for height in range(1, HEIGHTS + 1):
        for _ in range(CAPTURES_PER_HEIGHT):
            began = time.perf_counter()
            response = client.post(f"/api/sessions/{session}/captures", json={"height": height})
            assert response.status_code == 201, response.text
            assert len(response.json()["cameras"]) == CAMERAS
            capture_s.append(time.perf_counter() - began)
    captured = time.perf_counter()
    job = client.post(f"/api/sessions/{session}/calibrate").json()["job_id"]
    while (status := client.get(f"/api/jobs/{job}").json())["status"] in ("queued", "running"):
        assert time.perf_counter() - captured < JOB_TIMEOUT_S
        time.sleep(0.5)
    finished = time.perf_counter()
    assert status["status"] == "succeeded", status
    current = client.get("/api/extrinsics").json()
    assert current["version"] == status["version"] and len(current["cameras"]) == CAMERAS

    return {
        "captures": len(capture_s), "capture_mean_s": round(sum(capture_s) / len(capture_s), 2),
        "capture_max_s": round(max(capture_s), 2), "captures_s": round(captured - started, 1),
        "calibrate_and_publish_s": round(finished - captured, 1), "flow_s": round(finished - started, 1),
        "load_average_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }

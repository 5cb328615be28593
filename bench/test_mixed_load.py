"""Issue 9's load test: ``GET /api/extrinsics`` and the camera previews together, on loopback, for
30 s, with wrk (run: pytest bench/test_mixed_load.py -m bench -s; skipped without wrk:
``apt-get install wrk``). Writes bench/results/mixed_load.md and mixed_load.json.

The service runs in its own process (uvicorn, one worker, access log off, as ``booth serve``) over
the quick virtual booth with one published calibration and one captured position, so every camera
has a preview. Two wrk processes load it at once, each connection a polling client (wrk's ``delay``):
100 reconstruction hosts polling the extrinsics ten times a second, and 12 operator-page preview
panes (one per camera) refreshing twice a second. wrk measures each response from its request,
leaving out the wait between polls; its Lua ``done`` hook reports the percentiles as JSON.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench.conftest import RESULTS, record
from bench.test_api_load import SERVER, STARTUP_TIMEOUT_S, free_port, published_data
from service.auth import create_token
from service.store import Role, open_store

pytestmark = pytest.mark.bench

DURATION_S = 30
EXTRINSICS_CLIENTS, EXTRINSICS_PERIOD_MS = 100, 100
PREVIEW_CLIENTS, PREVIEW_PERIOD_MS = 12, 500
WRK_TIMEOUT_S = 5  # a response slower than this counts as an error
# the shared machine: the budgets say "no error, and neither route starved", not a latency target
MIN_SHARE_OF_TARGET_RATE = 0.5
REPORT = """-- wrk Lua: each connection polls (delay), requests rotate over PATHS, done() prints JSON
local paths = {%(paths)s}
local counter = 0
request = function()
  counter = counter %% #paths + 1
  return wrk.format("GET", paths[counter])
end
delay = function() return %(period_ms)d end
done = function(summary, latency, requests)
  local e = summary.errors
  io.write(string.format('\\nRESULT {"requests": %%d, "duration_us": %%d, "connect": %%d, "read": %%d, ' ..
    '"write": %%d, "status": %%d, "timeout": %%d, "p50_us": %%d, "p95_us": %%d, "p99_us": %%d, "max_us": %%d}\\n',
    summary.requests, summary.duration, e.connect, e.read, e.write, e.status, e.timeout,
    latency:percentile(50), latency:percentile(95), latency:percentile(99), latency.max))
end
"""


@pytest.fixture(scope="module")
def wrk() -> str:
    found = shutil.which("wrk")
    if found is None:
        pytest.skip("wrk is not installed (Debian: apt-get install wrk); the mixed load test needs it")
    return found


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[int, str, list[str]]]:
    """The service on a free loopback port: (port, reader-and-operator token, camera serials)."""
    data = tmp_path_factory.mktemp("mixed-load")
    published_data(data)
    store = open_store(data / "booth.db")
    token = create_token(store, Role.OPERATOR, "mixed load test")[1]
    store.close()
    port = free_port()
    process = subprocess.Popen([sys.executable, "-c", SERVER, str(data), str(port)],
                               cwd=Path(__file__).resolve().parents[1], env={**os.environ, "PYTHONWARNINGS": "ignore"})
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {token}"}
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        try:
            httpx.get(f"{base}/api/health", timeout=1.0).raise_for_status()
            break
        except httpx.HTTPError:
            assert process.poll() is None and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.2)
    try:
        serials = [serial for row in httpx.get(f"{base}/api/booth", headers=headers).json()["rows"] for serial in row]
        session = httpx.post(f"{base}/api/sessions", json={"name": "load"}, headers=headers).json()["id"]
        captured = httpx.post(f"{base}/api/sessions/{session}/captures", json={"height": 1}, headers=headers,
                              timeout=STARTUP_TIMEOUT_S)
        assert captured.status_code == 201, captured.text  # every camera now has a frame to preview
        for serial in serials:  # the first preview of a frame segments it; later ones are served from memory
            assert httpx.get(f"{base}/api/cameras/{serial}/preview", headers=headers).status_code == 200
        yield port, token, serials
    finally:
        process.terminate()
        process.wait(timeout=STARTUP_TIMEOUT_S)


def _start_wrk(wrk: str, script: Path, port: int, token: str, connections: int, paths: list[str],
               period_ms: int) -> subprocess.Popen[str]:
    script.write_text(REPORT % {"paths": ", ".join(json.dumps(path) for path in paths), "period_ms": period_ms},
                      encoding="utf-8")
    return subprocess.Popen(
        [wrk, "-t1", f"-c{connections}", f"-d{DURATION_S}s", f"--timeout={WRK_TIMEOUT_S}s", "-s", str(script),
         "-H", f"Authorization: Bearer {token}", f"http://127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _result(process: subprocess.Popen[str]) -> dict[str, float]:
    output, _ = process.communicate(timeout=DURATION_S * 4)
    line = next((line for line in output.splitlines() if line.startswith("RESULT ")), None)
    assert process.returncode == 0 and line is not None, output
    raw = json.loads(line.removeprefix("RESULT "))
    duration_s = raw["duration_us"] / 1e6
    errors = raw["connect"] + raw["read"] + raw["write"] + raw["status"] + raw["timeout"]
    return {"requests": raw["requests"], "errors": errors, "non_2xx": raw["status"], "timeouts": raw["timeout"],
            "requests_per_s": round(raw["requests"] / duration_s, 1),
            **{f"{key}_ms": round(raw[f"{key}_us"] / 1000, 2) for key in ("p50", "p95", "p99", "max")}}


def _markdown(results: dict[str, dict[str, float]], load: dict[str, float], cpu: str) -> str:
    lines = [
        "# Mixed API load (issue 9)",
        "",
        f"`GET /api/extrinsics` ({EXTRINSICS_CLIENTS} clients polling every {EXTRINSICS_PERIOD_MS} ms) and "
        f"`GET /api/cameras/{{serial}}/preview` ({PREVIEW_CLIENTS} clients, one per camera, every "
        f"{PREVIEW_PERIOD_MS} ms) together for {DURATION_S} s against one uvicorn process on loopback "
        "(quick virtual booth), measured by two wrk processes (`bench/test_mixed_load.py`).",
        "",
        "| route | requests | req/s | p50 ms | p95 ms | p99 ms | max ms | errors |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for route, values in results.items():
        lines.append(f"| `{route}` | {values['requests']} | {values['requests_per_s']} | {values['p50_ms']} | "
                     f"{values['p95_ms']} | {values['p99_ms']} | {values['max_ms']} | {values['errors']} |")
    lines += ["", f"Machine: {os.cpu_count()} cores of {cpu}, Python {sys.version.split()[0]}; load average (1 min) "
              f"{load['before']} before, {load['after']} after (the machine is shared).", ""]
    return "\n".join(lines)


def _cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def test_extrinsics_and_previews_under_load_together(wrk: str, server: tuple[int, str, list[str]],
                                                     tmp_path: Path) -> None:
    port, token, serials = server
    load_before = os.getloadavg()[0]
    extrinsics = _start_wrk(wrk, tmp_path / "extrinsics.lua", port, token, EXTRINSICS_CLIENTS, ["/api/extrinsics"],
                            EXTRINSICS_PERIOD_MS)
    previews = _start_wrk(wrk, tmp_path / "previews.lua", port, token, PREVIEW_CLIENTS,
                          [f"/api/cameras/{serial}/preview" for serial in serials], PREVIEW_PERIOD_MS)
    results = {"GET /api/extrinsics": _result(extrinsics), "GET /api/cameras/{serial}/preview": _result(previews)}
    load = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}

    record("mixed_load", {"duration_s": DURATION_S, "routes": results, "load_average_1min": load,
                          "clients": {"extrinsics": [EXTRINSICS_CLIENTS, EXTRINSICS_PERIOD_MS],
                                      "previews": [PREVIEW_CLIENTS, PREVIEW_PERIOD_MS]}})
    (RESULTS / "mixed_load.md").write_text(_markdown(results, load, _cpu_name()), encoding="utf-8")

    assert all(values["errors"] == 0 for values in results.values()), results
    for (route, values), (clients, period_ms) in zip(results.items(), [(EXTRINSICS_CLIENTS, EXTRINSICS_PERIOD_MS),
                                                                      (PREVIEW_CLIENTS, PREVIEW_PERIOD_MS)],
                                                     strict=True):
        target = clients * 1000 / period_ms
        assert values["requests_per_s"] >= target * MIN_SHARE_OF_TARGET_RATE, (route, values, target)

"""Issue 7's API bound: GET /api/extrinsics p99 <= 10 ms with 100 concurrent clients on loopback for
30 s, zero errors (run: pytest bench/test_api_load.py -m bench -s).

The service runs in its own process (uvicorn, one worker, access log off) on 127.0.0.1; the clients
are plain asyncio streams with keep-alive, so the client's own overhead stays small next to the
server's. Each client polls: a request, its response, then it waits out the rest of its period, as a
reconstruction host checking for a new calibration does. A closed-loop run (no waiting) measures
the throughput ceiling, reported for reference.
"""

from __future__ import annotations

import asyncio
import gc
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench.conftest import record
from calibration.transforms import random_transform
from service.auth import create_token
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import GateVerdict, Publisher
from service.store import Role, open_store

pytestmark = pytest.mark.bench

CLIENTS = 100
DURATION_S = 30.0
CEILING_DURATION_S = 10.0  # the closed-loop throughput run is informative only
PERIOD_S = 0.1  # each client polls ten times a second: 1000 requests per second in all
P99_BUDGET_MS = 10.0
STARTUP_TIMEOUT_S = 60.0
REQUEST_TIMEOUT_S = 5.0
ROWS, COLS = 3, 4
PHASE_SEED = 3  # each client's start within its first period, seeded


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def published_data(data: Path) -> str:
    """A data folder with one current 12-camera version; returns a reader token."""
    rng = np.random.default_rng(7)
    cameras = [CameraExtrinsics(serial=f"2136220701{r}{c}", row=r, col=c, observations=24, residual_mm=0.8,
                                residual_deg=0.1, T_reference_from_camera=(np.eye(4) if (r, c) == (1, 1)
                                                                          else random_transform(rng)).tolist())
               for r in range(1, ROWS + 1) for c in range(1, COLS + 1)]
    document = ExtrinsicsDocument(created_at="2026-12-12T03:00:00Z", reference_camera=cameras[0].serial,
                                  method="paper", cameras=cameras, metrics={"total": {"position_error_mm": 0.9}})
    store = open_store(data / "booth.db")
    Publisher(store, data / "versions").publish(document, origin="calibrate", verdict=GateVerdict(True, ()),
                                                make_current=True, reason="first calibration")
    token = create_token(store, Role.READER, "load test")[1]
    store.close()
    return token


SERVER = """
import gc, sys, uvicorn
from pathlib import Path
from cameras.virtual_backend import VirtualBackend
from service.app import create_app
from service.settings import load_settings
settings = load_settings(data_dir=Path(sys.argv[1]), port=int(sys.argv[2]), nightly_cron="")
app = create_app(settings, backend=VirtualBackend("quick", seed=11), start_worker=False, start_scheduler=False)
gc.freeze()  # as `booth serve` does
uvicorn.run(app, host="127.0.0.1", port=settings.port, log_level="warning", access_log=False)
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[int, str]]:
    data = tmp_path_factory.mktemp("load")
    token = published_data(data)
    port = free_port()
    process = subprocess.Popen([sys.executable, "-c", SERVER, str(data), str(port)],
                               cwd=Path(__file__).resolve().parents[1], env={**os.environ, "PYTHONWARNINGS": "ignore"})
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            assert process.poll() is None and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.1)
    yield port, token
    process.terminate()
    process.wait(timeout=STARTUP_TIMEOUT_S)


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    length = next(int(line.split(":", 1)[1]) for line in lines[1:] if line.lower().startswith("content-length:"))
    return status, await reader.readexactly(length)


async def _client(port: int, request: bytes, until: float, period_s: float, phase: float, latencies: list[float],
                  errors: list[str]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    next_at = time.perf_counter() + phase * period_s  # independent clients do not poll in lockstep
    try:
        while (now := time.perf_counter()) < until:
            if period_s:
                await asyncio.sleep(max(0.0, next_at - now))
                next_at += period_s
            started = time.perf_counter()
            writer.write(request)
            try:
                status, body = await asyncio.wait_for(_read_response(reader), REQUEST_TIMEOUT_S)
            except (TimeoutError, asyncio.IncompleteReadError, ConnectionError) as error:
                errors.append(repr(error))
                return
            latencies.append(time.perf_counter() - started)
            if status != 200 or not body.startswith(b"{"):
                errors.append(f"status {status}")
    finally:
        writer.close()


def _load_without_gc(port: int, token: str, duration_s: float, period_s: float) -> tuple[list[float], list[str]]:
    """The load, with the client's garbage collector off: its pauses would count as server latency."""
    gc.disable()
    try:
        return asyncio.run(_load(port, token, duration_s, period_s))
    finally:
        gc.enable()


async def _load(port: int, token: str, duration_s: float, period_s: float) -> tuple[list[float], list[str]]:
    request = (f"GET /api/extrinsics HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: Bearer {token}\r\n"
               "Accept: application/json\r\n\r\n").encode()
    latencies: list[float] = []
    errors: list[str] = []
    phases = np.random.default_rng(PHASE_SEED).uniform(0.0, 1.0, CLIENTS)
    start = time.perf_counter()
    await asyncio.gather(*(
        _client(port, request, start + duration_s, period_s, phase, latencies, errors) for phase in phases))
    return latencies, errors


def _summary(latencies: list[float], errors: list[str], duration_s: float) -> dict[str, float]:
    milliseconds = np.asarray(latencies) * 1000
    return {
        "clients": CLIENTS, "duration_s": duration_s, "requests": len(latencies), "errors": len(errors),
        "requests_per_s": round(len(latencies) / duration_s, 1),
        "p50_ms": round(float(np.percentile(milliseconds, 50)), 2),
        "p95_ms": round(float(np.percentile(milliseconds, 95)), 2),
        "p99_ms": round(float(np.percentile(milliseconds, 99)), 2),
        "max_ms": round(float(milliseconds.max()), 2),
    }


def test_get_extrinsics_p99_under_10_ms_with_100_polling_clients(server: tuple[int, str]) -> None:
    port, token = server
    load_before = os.getloadavg()[0]  # the machine is shared: say how busy it was
    latencies, errors = _load_without_gc(port, token, DURATION_S, PERIOD_S)
    ceiling, ceiling_errors = _load_without_gc(port, token, CEILING_DURATION_S, 0.0)

    summary = _summary(latencies, errors, DURATION_S)
    summary["poll_period_s"] = PERIOD_S
    summary["load_average_1min"] = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
    summary["closed_loop"] = _summary(ceiling, ceiling_errors, CEILING_DURATION_S)
    record("api_load", summary)

    assert errors == [] and ceiling_errors == []
    assert summary["requests"] >= CLIENTS * DURATION_S / PERIOD_S * 0.9  # the clients kept their pace
    assert summary["p99_ms"] <= P99_BUDGET_MS, summary

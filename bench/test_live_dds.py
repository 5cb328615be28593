"""Issue 14's live-booth targets, measured over DDS on loopback (run: pytest bench/test_live_dds.py -m bench -s).

The standard virtual booth (12 cameras at 848 x 480, 6 heights x 4 captures, 3 frames each) is
served by four ``booth camera-host`` processes of three cameras each at 15 fps (``BENCH_LIVE_FPS``), at
niceness 10 (``BENCH_HOST_NICENESS``: they stand for the booth's camera PCs); the service runs
live on it (``dds_domain``), as ``booth serve --dds-domain N`` would, behind FastAPI's TestClient.
While the operator page is emulated (each camera's preview asked for every 0.9 s, two requests in
flight, as ``web/booth.js`` does), a session of 24 captures is taken: before each, the hosts switch
to the next position (the operator moved the cube) and the capture is posted half a second later.
Then one host is killed (``kill -9``) and restarted. Figures:

- request to answer of each capture (burst, stillness check, durable writes): target <= 3 s; and request
  to the end of its cube check (every camera's extraction kept for the calibration, which the service
  runs after answering; the next capture is posted once it has ended, as an operator moving the cube would);
- each camera's preview refresh rate while the page is open, and the camera starts, stops and
  restarts during the session: targets >= 1 Hz and zero;
- the killed host's cameras reported disconnected (target <= 10 s) and capturing again after the
  host's restart (target <= 15 s);
- the calibration of the session captured this way against the same recordings read from disk,
  both against ground truth: as accurate.

The machine is shared: the load is recorded with the figures, and the bounds are checked on them.
"""

from __future__ import annotations

import os
import shutil
import signal
import statistics
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.conftest import record
from calibration.metrics import ground_truth_errors
from cameras.booth_config import load_booth_config
from cameras.interface import CameraState
from cameras.live import LiveBackend
from cameras.recording_set import load_ground_truth, open_recording_set
from service.app import create_app
from service.auth import create_token
from service.pipeline import run_calibration, segmentation_params
from service.settings import load_settings
from service.store import Role, open_store
from tests.dds_booth import camera_hosts, free_domain

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

pytestmark = [pytest.mark.bench, pytest.mark.timeout(3600)]

FPS = int(os.environ.get("BENCH_LIVE_FPS", "15"))  # a 2-core host carries 12 cameras at 6-15 fps
CAPTURE_TOML = f"""
[capture]
frames = 3
fps = {FPS}
"""
HOST = "testserver"
PREVIEW_PERIOD_S = 0.9  # web/booth.js PREVIEW_PERIOD_MS
PREVIEW_CONCURRENCY = 2  # web/booth.js PREVIEW_CONCURRENCY
# The hosts stand for the booth's camera PCs: at this niceness (BENCH_HOST_NICENESS) they leave the cores
# to the service first, whose figures these are; 0 shares the cores equally (the hosts' publishing then
# takes most of them: the figures of both are in the README)
HOST_NICENESS = int(os.environ.get("BENCH_HOST_NICENESS", "10"))
CUBE_PLACED_S = 0.5  # between the hosts serving the next position and the capture: the operator's click
READY_TIMEOUT_S = 180.0
CAPTURE_BUDGET_S = 3.0
PREVIEW_MIN_HZ = 1.0
REPORTED_BUDGET_S = 10.0
BACK_BUDGET_S = 15.0
ACCURACY_SLACK_DEG, ACCURACY_SLACK_MM = 0.005, 0.05  # "as accurate": within these of the recordings read from disk
POLL_S = 0.1


def wait_for(condition: Callable[[], Any], what: str, timeout_s: float = READY_TIMEOUT_S) -> float:
    """Seconds until ``condition`` held (polled every POLL_S); fails after ``timeout_s``."""
    started = time.monotonic()
    while time.monotonic() - started < timeout_s:
        if condition():
            return time.monotonic() - started
        time.sleep(POLL_S)
    pytest.fail(f"not within {timeout_s:g} s: {what}")


def load() -> float:
    return os.getloadavg()[0]


class Page:
    """The operator page's preview loop: every camera asked for about every PREVIEW_PERIOD_S, at most
    PREVIEW_CONCURRENCY requests in flight; records when each camera got a new image."""

    def __init__(self, client: TestClient, headers: dict[str, str], serials: tuple[str, ...]) -> None:
        self.client, self.headers = client, headers
        self.due = dict.fromkeys(serials, 0.0)
        self.answered: dict[str, list[float]] = {serial: [] for serial in serials}
        self.statuses: dict[int, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, daemon=True) for _ in range(PREVIEW_CONCURRENCY)]

    def __enter__(self) -> Page:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join()

    def _next(self) -> str | None:
        with self._lock:
            serial, due = min(self.due.items(), key=lambda item: item[1])
            if due > time.monotonic():
                return None
            self.due[serial] = float("inf")  # in flight
            return serial

    def _run(self) -> None:
        while not self._stop.is_set():
            serial = self._next()
            if serial is None:
                self._stop.wait(0.02)
                continue
            asked = time.monotonic()
            response = self.client.get(f"/api/cameras/{serial}/preview", headers=self.headers)
            with self._lock:
                self.statuses[response.status_code] = self.statuses.get(response.status_code, 0) + 1
                if response.status_code == 200:
                    self.answered[serial].append(time.monotonic())
                self.due[serial] = asked + PREVIEW_PERIOD_S

    def rates_hz(self, since_s: float, until_s: float) -> dict[str, float]:
        with self._lock:
            return {serial: sum(since_s <= t <= until_s for t in times) / (until_s - since_s)
                    for serial, times in self.answered.items()}


def errors_of(recordings: Path, truth: Any) -> dict[str, float]:
    run = run_calibration(recordings, "global", workers=2)
    errors = ground_truth_errors(run.result.transforms, truth.T_reference_from_camera, run.result.reference_camera)
    others = [e for e in errors.cameras if e.serial != run.result.reference_camera]
    return {"max_rotation_deg": errors.max_rotation_deg, "max_translation_mm": errors.max_translation_mm,
            "median_rotation_deg": float(np.median([e.rotation_deg for e in others])),
            "median_translation_mm": float(np.median([e.translation_mm for e in others]))}


@pytest.fixture(scope="module")
def service(standard_set: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    data = tmp_path_factory.mktemp("live-dds")
    (data / "booth.toml").write_text((standard_set / "booth.toml").read_text() + CAPTURE_TOML, encoding="utf-8")
    booth = load_booth_config(data / "booth.toml")
    domain = free_domain()
    groups = [list(booth.serials[start:start + 3]) for start in range(0, 12, 3)]
    store = open_store(data / "booth.db")
    operator = create_token(store, Role.OPERATOR)[1]
    store.close()
    settings = load_settings(data_dir=data, dds_domain=domain, nightly_cron="", allowed_hosts=[HOST])
    with camera_hosts(standard_set, groups, domain, fps=FPS, niceness=HOST_NICENESS) as hosts:
        backend = LiveBackend(booth, dds_domain=domain, segmentation=segmentation_params(booth))
        client = TestClient(create_app(settings, backend=backend, start_worker=False))
        with client:
            yield {"client": client, "headers": {"Authorization": f"Bearer {operator}"}, "backend": backend,
                   "hosts": hosts, "booth": booth, "data": data}


def test_live_booth_over_dds(service: dict[str, Any], standard_set: Path) -> None:
    client, headers, backend = service["client"], service["headers"], service["backend"]
    hosts, booth = service["hosts"], service["booth"]
    figures: dict[str, Any] = {"cameras": len(booth.serials), "fps": FPS, "resolution": "848x480", "hosts": 4,
                               "host_niceness": HOST_NICENESS}
    started = time.monotonic()
    figures["all_streaming_s"] = round(wait_for(
        lambda: all(h.state == CameraState.READY for h in backend.health().values()), "every camera streaming"), 1)
    figures["bandwidth_plan"] = backend.plan().describe()
    print(f"all streaming after {figures['all_streaming_s']} s", flush=True)
    session = client.post("/api/sessions", json={"name": "live over DDS"}, headers=headers).json()["id"]
    positions = sorted(open_recording_set(standard_set).positions)
    before = {serial: (s.starts, s.stops, s.restarts) for serial, s in backend.streams().items()}

    captures_s, checked_s, loads, frames_s, stillness_s = [], [], [], [], []
    with Page(client, headers, booth.serials) as page:
        page_open = time.monotonic()
        for position in positions:
            hosts.switch(position)
            time.sleep(CUBE_PLACED_S)
            asked = time.monotonic()
            response = client.post(f"/api/sessions/{session}/captures", json={"height": int(position[1:3])},
                                   headers=headers)
            captures_s.append(time.monotonic() - asked)
            loads.append(load())
            frames_s.append(backend.last_capture_s["frames"])
            stillness_s.append(backend.last_capture_s["stillness"])
            assert response.status_code == 201, response.text
            client.app.state.context.desk.finish_check()
            checked_s.append(time.monotonic() - asked)
            print(f"{position}: {captures_s[-1]:.2f} s, checked after {checked_s[-1]:.2f} s (load {loads[-1]:.1f})",
                  flush=True)
            body = response.json()
            assert all(camera["ok"] for camera in body["cameras"]), body
        page_closed = time.monotonic()
        rates = page.rates_hz(page_open + 2 * PREVIEW_PERIOD_S, page_closed)
        statuses = dict(page.statuses)
    after = {serial: (s.starts, s.stops, s.restarts) for serial, s in backend.streams().items()}
    changed = {serial: (before[serial], after[serial]) for serial in after if after[serial] != before[serial]}
    figures |= {
        "captures": len(captures_s),
        "capture_s": {"median": round(statistics.median(captures_s), 2), "max": round(max(captures_s), 2),
                      "min": round(min(captures_s), 2)},
        "cube_check_ended_s": {"median": round(statistics.median(checked_s), 2), "max": round(max(checked_s), 2)},
        "of_which_frames_s": {"median": round(statistics.median(frames_s), 2), "max": round(max(frames_s), 2)},
        "of_which_stillness_s": {"median": round(statistics.median(stillness_s), 2),
                                 "max": round(max(stillness_s), 2)},
        "preview_hz_per_camera": {"min": round(min(rates.values()), 2), "median": round(statistics.median(
            rates.values()), 2)},
        "preview_statuses": statuses,
        "camera_starts_stops_restarts_during_session": changed or "none",
        "load_during_session": {"min": round(min(loads), 1), "max": round(max(loads), 1)},
    }

    lost = hosts.groups[1]
    hosts.kill(1, signal.SIGKILL)
    figures["killed_host_reported_s"] = round(wait_for(
        lambda: all(backend.health()[s].state == CameraState.DISCONNECTED for s in lost),
        "the killed host's cameras reported", 60.0), 1)
    restarting = time.monotonic()
    hosts.restart(1)  # the host reads its recordings again before it says ready: its own start, not ours
    figures["host_restart_to_ready_s"] = round(time.monotonic() - restarting, 1)

    def capturing() -> bool:
        results = {r.serial: r for r in backend.capture(1, 3, lost).results}
        return all(results[s].recording is not None for s in lost)

    figures["restarted_host_capturing_s"] = round(wait_for(capturing, "the restarted host's cameras capturing",
                                                           60.0), 1)
    figures["load_at_kill"] = round(load(), 1)

    folder = next(p for p in (service["data"] / "sessions").iterdir() if p.is_dir())
    session_copy = service["data"] / "captured"
    shutil.copytree(folder, session_copy, ignore=shutil.ignore_patterns("*.features.npz"))
    truth = load_ground_truth(standard_set)
    figures["accuracy_captured_over_dds"] = {k: round(v, 4) for k, v in errors_of(session_copy, truth).items()}
    figures["accuracy_read_from_disk"] = {k: round(v, 4) for k, v in errors_of(standard_set, truth).items()}
    figures["total_s"] = round(time.monotonic() - started, 1)
    record(f"live_dds_{FPS}fps", figures)

    assert figures["capture_s"]["max"] <= CAPTURE_BUDGET_S, "a 12-camera capture over DDS within 3 s"
    assert figures["preview_hz_per_camera"]["min"] >= PREVIEW_MIN_HZ
    assert not changed, "no camera started, stopped or restarted while the page was open"
    assert figures["killed_host_reported_s"] <= REPORTED_BUDGET_S
    assert figures["restarted_host_capturing_s"] <= BACK_BUDGET_S
    dds, disk = figures["accuracy_captured_over_dds"], figures["accuracy_read_from_disk"]
    assert dds["max_rotation_deg"] <= disk["max_rotation_deg"] + ACCURACY_SLACK_DEG
    assert dds["max_translation_mm"] <= disk["max_translation_mm"] + ACCURACY_SLACK_MM

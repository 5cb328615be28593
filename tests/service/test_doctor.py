"""``GET /api/doctor`` and ``booth doctor`` over a playback booth: the route's report and its roles, one
check at a time, and the command asking a running service (with its token) or opening the booth itself.

The live booth's checks (frame rates, hosts, clocks) run against real camera hosts in
``tests/cameras/test_multihost.py``; here the booth is a recording set, whose report says nothing streams
and checks what its last frames show.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from cameras.doctor import Severity
from cameras.playback_backend import PlaybackBackend
from service.app import create_app
from service.auth import create_token
from service.doctor import DoctorDesk, DoctorError, doctor_command
from service.settings import Settings, load_settings
from service.store import Role, open_store
from tests.service.test_api import quick_recordings

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

HOST = "testserver"
SERVER_START_S = 60.0


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _settings(data: Path, recordings: Path, port: int | None = None) -> Settings:
    return load_settings(data_dir=data, playback_dir=recordings, nightly_cron="", allowed_hosts=[HOST, "127.0.0.1"],
                         host="127.0.0.1", port=port or _free_port())


def _tokens(data: Path) -> dict[Role, str]:
    store = open_store(data / "booth.db")
    try:
        return {role: create_token(store, role)[1] for role in (Role.OPERATOR, Role.READER)}
    finally:
        store.close()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)


@pytest.fixture(scope="module")
def service(recordings: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, dict[Role, str]]]:
    data = tmp_path_factory.mktemp("doctor")
    tokens = _tokens(data)
    with TestClient(create_app(_settings(data, recordings), start_worker=False)) as client:
        yield client, tokens


def _auth(tokens: dict[Role, str], role: Role) -> dict[str, str]:
    return {"Authorization": f"Bearer {tokens[role]}"}


def test_the_route_reports_every_camera_and_says_a_recorded_booth_streams_nothing(service: Any) -> None:
    client, tokens = service
    session = client.post("/api/sessions", json={}, headers=_auth(tokens, Role.OPERATOR)).json()["id"]
    assert client.post(f"/api/sessions/{session}/captures", json={"height": 1},
                       headers=_auth(tokens, Role.OPERATOR)).status_code == 201

    response = client.get("/api/doctor", headers=_auth(tokens, Role.OPERATOR))

    assert response.status_code == 200 and response.headers["cache-control"] == "no-store"
    report = response.json()
    assert report["backend"] == "playback" and report["source"] == "service" and report["verdict"] == "warn"
    assert [f["check"] for f in report["findings"]] == ["booth"]
    assert "nothing streams" in report["findings"][0]["detail"]
    cameras = {camera["serial"]: camera for camera in report["cameras"]}
    assert len(cameras) == 12 and {(c["row"], c["col"]) for c in cameras.values()} == {
        (row, col) for row in (1, 2, 3) for col in (1, 2, 3, 4)}
    for camera in cameras.values():  # the last capture's frames: a fill rate and the booth's floor or a wall
        assert camera["verdict"] == "ok" and camera["fps"] is None and camera["depth_size"] == "424x240"
        assert 0.8 < camera["fill_rate"] <= 1.0
        assert camera["surface"] is not None and 0.0 < camera["surface"]["subpixel_rms_px"] < 0.25
    assert report["hosts"] == []


def test_the_route_is_for_operators_and_bounds_its_window(service: Any) -> None:
    client, tokens = service

    assert client.get("/api/doctor", headers=_auth(tokens, Role.READER)).status_code == 403
    assert client.get("/api/doctor").status_code == 401
    too_short = client.get("/api/doctor?window_s=0.2", headers=_auth(tokens, Role.OPERATOR))
    assert too_short.status_code == 422 and "window_s" in too_short.text


class SlowHealth:
    """A playback booth whose health() waits for ``release``: a doctor check in progress, held."""

    def __init__(self, root: Path) -> None:
        self.inner = PlaybackBackend(root)
        self.name, self.booth = self.inner.name, self.inner.booth
        self.entered, self.release = threading.Event(), threading.Event()
        self.calls = 0

    def health(self) -> dict:
        self.calls += 1
        self.entered.set()
        assert self.release.wait(30)
        return self.inner.health()

    def latest_frame(self, serial: str) -> Any:
        return self.inner.latest_frame(serial)


def test_a_check_asked_for_while_one_runs_gets_that_ones_report(recordings: Path) -> None:
    backend = SlowHealth(recordings)
    desk = DoctorDesk(backend)  # type: ignore[arg-type]
    reports: list[Any] = []
    first = threading.Thread(target=lambda: reports.append(desk.check()))
    first.start()
    assert backend.entered.wait(30)
    second = threading.Thread(target=lambda: reports.append(desk.check()))
    second.start()
    time.sleep(0.2)  # the second request arrives while the first check runs
    backend.release.set()
    first.join(30)
    second.join(30)

    assert backend.calls == 1 and len(reports) == 2 and reports[0] is reports[1]


def test_booth_doctor_without_a_service_opens_the_booth_itself(recordings: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    settings = _settings(tmp_path, recordings)  # nothing listens on its port

    status = doctor_command(settings, as_json=True, window_s=1.0)

    report = json.loads(capsys.readouterr().out)
    assert status == 0 and report["source"] == "doctor" and report["verdict"] == Severity.WARN
    assert len(report["cameras"]) == 12 and all(c["state"] == "ready" for c in report["cameras"])

    doctor_command(settings, as_json=False, window_s=1.0)
    text = capsys.readouterr().out
    assert text.startswith("booth doctor: WARN (playback booth") and "213622070304" in text
    assert "fix: run booth doctor on the live booth" in text


@pytest.fixture
def running_service(recordings: Path, tmp_path: Path) -> Iterator[tuple[Settings, dict[Role, str]]]:
    """``booth serve`` in this process (uvicorn on a thread, a free port) over the playback booth."""
    tokens = _tokens(tmp_path)
    settings = _settings(tmp_path, recordings)
    server = uvicorn.Server(uvicorn.Config(create_app(settings, start_worker=False), host=settings.host,
                                           port=settings.port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="doctor-test-service", daemon=True)
    thread.start()
    deadline = time.monotonic() + SERVER_START_S
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "the service did not start"
    try:
        yield settings, tokens
    finally:
        server.should_exit = True
        thread.join(SERVER_START_S)


def test_booth_doctor_asks_a_running_service_with_its_token(running_service: Any, monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    settings, tokens = running_service
    monkeypatch.delenv("BOOTH_TOKEN", raising=False)
    with pytest.raises(DoctorError, match=r"holds the cameras: set BOOTH_TOKEN to an operator token"):
        doctor_command(settings, as_json=True)

    monkeypatch.setenv("BOOTH_TOKEN", tokens[Role.READER])
    with pytest.raises(DoctorError, match=r"refused the token"):
        doctor_command(settings, as_json=True)

    monkeypatch.setenv("BOOTH_TOKEN", tokens[Role.OPERATOR])
    assert doctor_command(settings, as_json=True, window_s=1.0) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["source"] == "service" and len(report["cameras"]) == 12

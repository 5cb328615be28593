"""Operations: ``/metrics`` (parsed by prometheus-client's own parser), readiness and systemd's
watchdog, structured JSON logs, the settings file, ``/docs`` from local files, problem types."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sqlite3
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from cameras.live.server import record_serial
from cameras.live.supervisor import relay_record
from cameras.virtual_backend import VirtualBackend
from service import logs, systemd
from service.app import create_app
from service.auth import create_token
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import GateVerdict
from service.settings import SETTINGS_FILE_ENV, SettingsError, load_settings, settings_file_for
from service.store import JobStatus, Role, open_store

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

QUICK_SEED = 11
NOTIFY_WAIT_S = 60.0  # bounded waits for a datagram from the service (a loaded machine starts slowly)
WATCHDOG_USEC = 400_000  # the test's watchdog: a ping every 0.2 s


@dataclass
class Running:
    client: TestClient
    reader: dict[str, str]
    operator: dict[str, str]
    data: Path


def _service(data: Path, *, start_worker: bool = True, **settings: object) -> tuple[TestClient, dict, dict]:
    store = open_store(data / "booth.db")
    reader, operator = create_token(store, Role.READER)[1], create_token(store, Role.OPERATOR)[1]
    store.close()
    app = create_app(load_settings(data_dir=data, nightly_cron="", **settings),
                     backend=VirtualBackend("quick", seed=QUICK_SEED), start_worker=start_worker)
    return TestClient(app), {"Authorization": f"Bearer {reader}"}, {"Authorization": f"Bearer {operator}"}


@pytest.fixture
def running(tmp_path: Path) -> Iterator[Running]:
    client, reader, operator = _service(tmp_path)
    with client:
        yield Running(client, reader, operator, tmp_path)


@contextlib.contextmanager
def write_lock(database: Path) -> Iterator[None]:
    """Another process's view: the database's write lock held until the block ends."""
    connection = sqlite3.connect(database, isolation_level=None)
    connection.execute("BEGIN IMMEDIATE")
    try:
        yield
    finally:
        connection.execute("ROLLBACK")
        connection.close()


# -- /metrics -------------------------------------------------------------------------------------


def _samples(text: str) -> dict[str, list[tuple[dict[str, str], float]]]:
    found: dict[str, list[tuple[dict[str, str], float]]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            found.setdefault(sample.name, []).append((sample.labels, sample.value))
    return found


def _by_serial(samples: list[tuple[dict[str, str], float]]) -> dict[str, float]:
    return {labels["serial"]: value for labels, value in samples}


@pytest.fixture
def idle(tmp_path: Path) -> Iterator[Running]:
    """The service without its serving worker: jobs stay as the test puts them."""
    client, reader, operator = _service(tmp_path, start_worker=False)
    with client:
        yield Running(client, reader, operator, tmp_path)


def test_metrics_parse_and_say_what_the_booth_cameras_jobs_and_disk_are_doing(idle: Running) -> None:
    running = idle
    context = running.client.app.state.context
    serials = list(context.backend.booth.serials)
    document = ExtrinsicsDocument(
        created_at="2026-12-12T03:00:00Z", reference_camera=serials[0], method="global",
        cameras=[CameraExtrinsics(serial=serial, row=1, col=index + 1, T_reference_from_camera=[
            [1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], observations=4,
            heldout_mm=0.25 + 0.01 * index, heldout_deg=0.02) for index, serial in enumerate(serials)])
    context.publisher.publish(document, origin="calibrate", verdict=GateVerdict(True, ()), make_current=True,
                              reason="first calibration")
    store = context.store
    for status in (JobStatus.SUCCEEDED, JobStatus.FAILED):
        job = store.enqueue_job("calibrate", None, "global", {})
        claimed = store.claim_job(f"test-{job.id}")
        assert claimed is not None and store.finish_job(claimed.id, claimed.lease, status)
    store.enqueue_job("calibrate", None, "global", {})  # stays queued
    assert store.claim_night("2026-12-12T03:00")
    store.update_night("2026-12-12T03:00", status="succeeded", action="none", reason="no drift", details={
        "drift": [{"serial": serials[1], "mm": 0.4, "deg": 0.05, "captures": 1, "note": ""},
                  {"serial": serials[2], "mm": None, "deg": None, "captures": 0, "note": "not calibrated"}]})

    response = running.client.get("/metrics", headers=running.reader)
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    assert response.headers["cache-control"] == "no-store"
    samples = _samples(response.text)

    assert _by_serial(samples["booth_camera_up"]) == dict.fromkeys(serials, 1.0)
    assert {labels["booth_camera_state"] for labels, value in samples["booth_camera_state"] if value} == {"ready"}
    assert _by_serial(samples["booth_camera_heldout_error_mm"])[serials[3]] == pytest.approx(0.28)
    assert _by_serial(samples["booth_camera_drift_mm"]) == {serials[1]: 0.4}  # unmeasured cameras have no sample
    assert samples["booth_calibration_current_version"] == [({}, 1.0)]
    jobs = {(labels["kind"], labels["status"]): value for labels, value in samples["booth_jobs"]}
    assert jobs == {("calibrate", "succeeded"): 1.0, ("calibrate", "failed"): 1.0, ("calibrate", "queued"): 1.0}
    counts = {labels["status"]: value for labels, value in samples["booth_job_duration_seconds_count"]}
    assert counts == {"failed": 1.0, "succeeded": 1.0}
    infinite = [value for labels, value in samples["booth_job_duration_seconds_bucket"] if labels["le"] == "+Inf"]
    assert infinite == [1.0, 1.0]
    assert samples["booth_data_free_bytes"][0][1] > 0
    assert samples["booth_ready"] == [({}, 0.0)]  # no worker runs in this test
    assert {labels["check"] for labels, value in samples["booth_check_ok"] if not value} == {"worker"}
    assert samples["booth_service_info"][0][0]["booth"] == "virtual"


def test_metrics_need_a_token_and_speak_openmetrics_when_asked(running: Running) -> None:
    assert running.client.get("/metrics").status_code == 401
    asked = running.client.get("/metrics", headers={**running.reader,
                                                    "Accept": "application/openmetrics-text; version=1.0.0"})
    assert asked.status_code == 200 and asked.headers["content-type"].startswith("application/openmetrics-text")
    assert asked.text.rstrip().endswith("# EOF")


def test_the_last_frame_age_and_resets_of_a_live_camera(running: Running) -> None:
    from service.metrics import camera_metrics  # noqa: PLC0415

    health = running.client.app.state.context.backend.health()
    serial = next(iter(health))
    stale = {serial: type(health[serial])(serial, health[serial].state, True, last_frame_time_s=100.0)}
    families = {family.name: family for family in camera_metrics(stale, {serial: 2}, now_s=130.0)}

    assert families["booth_camera_last_frame_age_seconds"].samples[0].value == pytest.approx(30.0)
    assert families["booth_camera_resets_24h"].samples[0].value == 2.0


# -- readiness and systemd ------------------------------------------------------------------------


def test_ready_names_what_fails_the_database_lock_the_disk_and_a_stopped_worker(tmp_path: Path) -> None:
    client, *_ = _service(tmp_path / "a")
    with client:
        ready = client.get("/api/ready")
        with write_lock(tmp_path / "a" / "booth.db"):
            locked = client.get("/api/ready")
    full_client, *_ = _service(tmp_path / "b", min_free_bytes=2**62)
    with full_client:
        full = full_client.get("/api/ready")
    idle_client, *_ = _service(tmp_path / "c", start_worker=False)
    with idle_client:
        idle = idle_client.get("/api/ready")

    assert ready.status_code == 200 and ready.json()["ready"] is True
    assert {check["name"] for check in ready.json()["checks"]} == {"camera_process", "worker", "database", "disk"}

    def failed(response: object) -> dict[str, str]:
        return {check["name"]: check["detail"] for check in response.json()["checks"] if not check["ok"]}

    assert locked.status_code == 503 and list(failed(locked)) == ["database"]
    assert "locked" in failed(locked)["database"]
    assert full.status_code == 503 and list(failed(full)) == ["disk"]
    assert "GiB free, min_free_bytes asks for" in failed(full)["disk"]
    assert idle.status_code == 503 and failed(idle) == {"worker": "the worker is not running"}


class NotifySocket:
    """systemd's side of sd_notify: a datagram socket whose messages the test reads."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "notify"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))

    def next(self, timeout_s: float = NOTIFY_WAIT_S) -> dict[str, str]:
        self.sock.settimeout(timeout_s)
        data = self.sock.recv(4096).decode()
        return dict(line.split("=", 1) for line in data.splitlines())

    def until(self, predicate: object, timeout_s: float = NOTIFY_WAIT_S) -> dict[str, str]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            message = self.next(max(0.1, end - time.monotonic()))
            if predicate(message):  # type: ignore[operator]
                return message
        raise AssertionError("no such notification")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[NotifySocket]:
    listener = NotifySocket(tmp_path)
    yield listener
    listener.close()


def test_the_watchdog_pings_only_while_a_restart_could_not_help(
    tmp_path: Path, notify_socket: NotifySocket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(systemd.NOTIFY_SOCKET_ENV, str(notify_socket.path))
    monkeypatch.setenv(systemd.WATCHDOG_USEC_ENV, str(WATCHDOG_USEC))
    monkeypatch.delenv(systemd.WATCHDOG_PID_ENV, raising=False)
    client, *_ = _service(tmp_path / "data", min_free_bytes=2**62)  # the disk is "full": unready, not dead
    with client:
        alive = notify_socket.until(lambda m: "WATCHDOG" in m)
        with write_lock(tmp_path / "data" / "booth.db"):
            wedged = notify_socket.until(lambda m: "database" in m.get("STATUS", ""))
        back = notify_socket.until(lambda m: "WATCHDOG" in m)

    assert alive["WATCHDOG"] == "1" and alive["STATUS"].startswith("not ready: disk:")
    assert "WATCHDOG" not in wedged and "the database cannot be written" in wedged["STATUS"]
    assert back["WATCHDOG"] == "1"


def test_sd_notify_outside_systemd_and_to_an_abstract_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(systemd.NOTIFY_SOCKET_ENV, raising=False)
    assert systemd.notify("READY=1") is False
    name = f"booth-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind("\0" + name)
        monkeypatch.setenv(systemd.NOTIFY_SOCKET_ENV, "@" + name)
        assert systemd.notify("READY=1", "STATUS=serving") is True
        assert listener.recv(100) == b"READY=1\nSTATUS=serving"
    monkeypatch.setenv(systemd.WATCHDOG_USEC_ENV, "30000000")
    monkeypatch.setenv(systemd.WATCHDOG_PID_ENV, str(os.getpid()))
    assert systemd.watchdog_interval_s() == 30.0
    monkeypatch.setenv(systemd.WATCHDOG_PID_ENV, str(os.getpid() + 1))
    assert systemd.watchdog_interval_s() is None  # meant for another process


def test_booth_serve_tells_systemd_it_is_ready_logs_json_and_stops_cleanly(
    tmp_path: Path, notify_socket: NotifySocket
) -> None:
    data = tmp_path / "data"
    store = open_store(data / "booth.db")
    create_token(store, Role.ADMIN)
    store.close()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, systemd.NOTIFY_SOCKET_ENV: str(notify_socket.path), SETTINGS_FILE_ENV: ""}
    script = Path(sys.executable).with_name("booth")
    process = subprocess.Popen([str(script), "serve", "--data", str(data), "--port", str(port), "--playback",
                                str(_tiny_recordings(tmp_path))], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               env=env, text=True)
    try:
        ready = notify_socket.until(lambda m: "READY" in m)
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # READY=1 came once the socket listens
        process.terminate()
        stopping = notify_socket.until(lambda m: "STOPPING" in m)
        _, stderr = process.communicate(timeout=NOTIFY_WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()

    assert ready == {"READY": "1", "STATUS": "serving"} and stopping == {"STOPPING": "1"}
    assert process.returncode == 0  # a graceful stop
    lines = [line for line in stderr.splitlines() if line.strip()]
    non_json = [line for line in lines if not line.startswith("{")]
    assert not non_json, non_json
    records = [json.loads(line) for line in lines]
    assert {"timestamp", "level", "logger", "message"} <= set(records[0])
    assert any("Uvicorn running on" in record["message"] for record in records)


def _tiny_recordings(tmp_path: Path) -> Path:
    from cameras.synth import synthesize  # noqa: PLC0415

    root = tmp_path / "recordings"
    scenario = tmp_path / "tiny.toml"
    scenario.write_text('base = "quick"\nname = "tiny"\n[depth]\nwidth = 64\nheight = 48\n[color]\nwidth = 64\n'
                        'height = 48\n[cube]\nheights_m = [1.47]\ncaptures_per_height = 1\n', encoding="utf-8")
    synthesize(root, scenario=str(scenario), seed=QUICK_SEED)
    return root


# -- logs -----------------------------------------------------------------------------------------


def test_json_logs_carry_the_job_and_the_camera_and_never_a_preview(capfd: pytest.CaptureFixture[str]) -> None:
    logging.config.dictConfig(logs.log_config(logs.LogFormat.JSON))
    try:
        camera_log = logging.getLogger("cameras.live")
        with logs.job_context(42):
            logging.getLogger("service.pipeline").info("refining %d cameras", 12)
        camera_log.warning("camera %s: hardware reset", "213622070102")  # the camera layer's convention
        relay_record(logging.WARNING, "cameras.live.server", "camera 213622070103: restarted", "213622070103")
        access = logging.getLogger("uvicorn.access")
        access.info('%s - "%s %s HTTP/%s" %d', "127.0.0.1:5000", "GET", "/api/cameras/213622070102/preview",
                    "1.1", 200)
        access.info('%s - "%s %s HTTP/%s" %d', "127.0.0.1:5000", "GET", "/api/extrinsics", "1.1", 200)
    finally:
        logging.config.dictConfig({"version": 1, "disable_existing_loggers": False,
                                   "root": {"handlers": [], "level": "WARNING"}})
    records = [json.loads(line) for line in capfd.readouterr().err.splitlines()]

    assert [record["message"] for record in records] == [
        "refining 12 cameras", "camera 213622070102: hardware reset", "camera 213622070103: restarted",
        '127.0.0.1:5000 - "GET /api/extrinsics HTTP/1.1" 200']
    assert records[0]["job_id"] == 42 and records[0]["logger"] == "service.pipeline"
    assert records[1]["serial"] == "213622070102" and records[1]["level"] == "WARNING"
    assert records[2]["serial"] == "213622070103" and records[2]["logger"] == "cameras.live.server"
    assert "job_id" not in records[1]  # outside the job's context


def test_the_worker_logs_each_job_with_its_id(idle: Running, caplog: pytest.LogCaptureFixture) -> None:
    context = idle.client.app.state.context
    job = context.store.enqueue_job("calibrate", None, "global", {})
    with caplog.at_level(logging.INFO, logger="service.worker"):
        context.worker.run_burst()

    mine = [record for record in caplog.records if getattr(record, "job_id", None) == job.id]
    assert [record.levelname for record in mine] == ["INFO", "WARNING"]  # started; failed (no session)
    assert "names no session" in mine[-1].getMessage()


# -- settings file --------------------------------------------------------------------------------


def test_the_settings_file_comes_from_config_the_environment_or_the_default_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    default, named, given = tmp_path / "etc.toml", tmp_path / "env.toml", tmp_path / "cli.toml"
    for path, port in ((default, 9001), (named, 9002), (given, 9003)):
        path.write_text(f"port = {port}\n", encoding="utf-8")
    monkeypatch.setattr("service.settings.DEFAULT_SETTINGS_FILE", default)
    monkeypatch.delenv(SETTINGS_FILE_ENV, raising=False)

    assert settings_file_for(None) == default
    monkeypatch.setenv(SETTINGS_FILE_ENV, str(named))
    assert settings_file_for(None) == named and settings_file_for(given) == given
    assert load_settings(settings_file=settings_file_for(given)).port == 9003
    monkeypatch.setenv(SETTINGS_FILE_ENV, "")
    assert settings_file_for(None) is None  # set empty: no file, not even the default
    default.unlink()
    monkeypatch.delenv(SETTINGS_FILE_ENV)
    assert settings_file_for(None) is None
    with pytest.raises(SettingsError, match=f"settings file {tmp_path / 'typo.toml'}: no such settings file"):
        load_settings(settings_file=tmp_path / "typo.toml")


def test_booth_commands_take_config_and_name_a_missing_file(tmp_path: Path) -> None:
    from service.cli import main  # noqa: PLC0415

    config = tmp_path / "service.toml"
    config.write_text(f'data_dir = "{tmp_path / "data"}"\n', encoding="utf-8")
    assert main(["token", "create", "--role", "reader", "--config", str(config)]) == 0
    assert (tmp_path / "data" / "booth.db").is_file()
    assert main(["token", "create", "--role", "reader", "--config", str(tmp_path / "nope.toml")]) == 1


# -- /docs and problem types ----------------------------------------------------------------------


def test_docs_are_served_from_the_package_with_no_address_outside_it(running: Running) -> None:
    page = running.client.get("/docs")
    assert page.status_code == 200
    assert "http://" not in page.text and "https://" not in page.text
    for asset in ("/docs-assets/swagger-ui-bundle.js", "/docs-assets/swagger-ui.css", "/docs-assets/favicon-32x32.png"):
        assert asset in page.text and running.client.get(asset).status_code == 200
    assert '"validatorUrl": null' in page.text
    assert running.client.get("/redoc").status_code == 404  # ReDoc would need a CDN


def test_a_camera_layer_record_names_the_camera_its_message_is_about() -> None:
    def record(message: str, *args: object) -> logging.LogRecord:
        return logging.LogRecord("cameras.live.streams", logging.WARNING, __file__, 1, message, args, None)

    assert record_serial(record("camera %s: no frame for %.1f s", "213622070104", 5.2)) == "213622070104"
    assert record_serial(record("captured %d of %d cameras", 12, 12)) is None

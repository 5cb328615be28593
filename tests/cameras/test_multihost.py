"""A booth across four PCs: four ``booth camera-host`` processes on loopback, one per pillar (three cameras
each), serve the quick virtual booth over DDS to ``booth serve`` (the service as the command builds it, on a
real HTTP port), as a booth of four camera PCs would.

In order, on one set of hosts: a whole session (every position switched to on every host, captured through
the API, calibrated) whose result matches the same recordings calibrated from disk; ``booth doctor --json``
asking the running service; a host stopped (SIGSTOP) in the middle of a capture and one killed (SIGKILL)
in the middle of another: each capture fails whole, naming the host and its cameras, nothing of it is
recorded, the extrinsics are served throughout, and the host, once back, is used again without a restart
of the service. Waits poll for an outcome with a generous deadline; nothing asserts elapsed time (the
figures are in ``bench/test_multihost.py``).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from scipy.spatial.transform import Rotation

from calibration.metrics import ground_truth_errors
from cameras.booth_config import BoothConfig, booth_config_to_toml, load_booth_config
from cameras.recording_set import GROUND_TRUTH_FILE, load_ground_truth
from service.app import create_app
from service.auth import create_token
from service.pipeline import run_calibration
from service.settings import load_settings
from service.store import Role, open_store
from tests.cameras.test_live_dds import kill_hard
from tests.dds_booth import CameraHosts, camera_hosts, free_domain
from tests.service.test_api import quick_recordings

FPS = 10  # four hosts, the service and its camera process on a shared 2-core machine
FRAMES = 4  # per capture: 0.4 s of frames, so a host stopped 0.1 s after the request is lost mid-capture
CAPTURE_TOML = {"frames": FRAMES, "fps": FPS, "depth_width": 424, "depth_height": 240, "color_width": 424,
                "color_height": 240, "warmup_frames": 5}
PILLARS = 4
LOSS_AFTER_S = 0.1  # after the capture request: the host goes while the capture collects its frames
DEADLINE_S = 90.0
SERVER_START_S = 120.0
CUBE_PLACED_S = 0.3  # between a host serving the next position and the capture (the operator's click)
SESSION = ("h01-c1", "h01-c2", "h02-c1", "h02-c2", "h03-c1", "h03-c2", "h04-c1", "h04-c2")  # the whole set
# The live session's bursts hold FRAMES copies of each served frame where the recordings hold one, and
# feature extraction samples its points from them, so the two solutions differ: by 0.3 mm with all 8
# positions; with 4 (one per height) by up to 1.8 mm / 0.09 deg, and the live solution's error against
# the truth then varied run to run by more than this slack (+0.04, +0.24, +0.72 mm): 4 positions pin the
# worst camera to 2.5-3 mm only. Against ground truth the two must be as accurate.
ACCURACY_SLACK_MM, ACCURACY_SLACK_DEG = 0.6, 0.03
POSE_MATCH_MM, POSE_MATCH_DEG = 5.0, 0.25  # every camera where the recordings put it (measured: 2.5-2.9 mm, 0.13 deg)


def wait_for(condition: Callable[[], Any], what: str, deadline_s: float = DEADLINE_S,
             state: Callable[[], Any] | None = None) -> Any:
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(0.25)
    pytest.fail(f"not within {deadline_s:g} s: {what}" + (f"; now: {state()}" if state is not None else ""))


@dataclass
class Booth:
    recordings: Path
    booth: BoothConfig
    hosts: CameraHosts
    api: httpx.Client
    url: str
    operator: str
    reader: str
    app: Any
    data: Path

    def headers(self, role: Role = Role.OPERATOR) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.operator if role == Role.OPERATOR else self.reader}"}

    def pillar(self, index: int) -> list[str]:
        return self.hosts.groups[index]

    def cameras(self) -> dict[str, dict[str, Any]]:
        return {c["serial"]: c for c in self.api.get("/api/cameras", headers=self.headers()).json()["data"]}

    def all_ready(self) -> bool:
        return all(camera["state"] == "ready" for camera in self.cameras().values())

    def not_ready(self) -> dict[str, str]:
        """The cameras not ready, with their state and detail (for a failure's message)."""
        return {serial: f"{c['state']}: {c['detail']}" for serial, c in self.cameras().items() if c["state"] != "ready"}

    def wait_ready(self, what: str) -> None:
        wait_for(self.all_ready, what, state=self.not_ready)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture(scope="module")
def booth(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Booth]:
    recordings = quick_recordings(tmp_path_factory)
    layout = load_booth_config(recordings / "booth.toml")
    pillars = [[row[col] for row in layout.rows] for col in range(PILLARS)]
    names = [f"pillar-{col + 1}" for col in range(PILLARS)]
    data = tmp_path_factory.mktemp("multihost")
    served = BoothConfig(layout.rows, layout.reference, layout.cube_edge_m, capture=dict(CAPTURE_TOML),
                         hosts={name: tuple(cameras) for name, cameras in zip(names, pillars, strict=True)})
    (data / "booth.toml").write_text(booth_config_to_toml(served), encoding="utf-8")
    store = open_store(data / "booth.db")
    operator, reader = create_token(store, Role.OPERATOR)[1], create_token(store, Role.READER)[1]
    store.close()
    domain = free_domain()
    port = _free_port()
    settings = load_settings(data_dir=data, dds_domain=domain, nightly_cron="", host="127.0.0.1", port=port,
                             allowed_hosts=["127.0.0.1"])
    with camera_hosts(recordings, pillars, domain, fps=FPS, names=names) as hosts:
        app = create_app(settings, start_worker=False)
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, name="multihost-service", daemon=True)
        thread.start()
        try:
            wait_for(lambda: server.started or not thread.is_alive(), "booth serve listening", SERVER_START_S)
            assert server.started, "the service did not start"
            url = f"http://127.0.0.1:{port}"
            with httpx.Client(base_url=url, timeout=60.0) as api:
                yield Booth(recordings, served, hosts, api, url, operator, reader, app, data)
        finally:
            server.should_exit = True
            thread.join(SERVER_START_S)


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))


def _translation_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]) * 1000)


def _subset(recordings: Path, positions: tuple[str, ...], folder: Path) -> Path:
    """A recording set of ``positions`` of ``recordings`` (linked, not copied)."""
    folder.mkdir()
    for name in ("booth.toml", GROUND_TRUTH_FILE):
        (folder / name).write_bytes((recordings / name).read_bytes())
    for position in positions:
        (folder / position).symlink_to(recordings / position, target_is_directory=True)
    return folder


def test_a_session_across_four_hosts_calibrates_as_the_recordings_do_from_disk(booth: Booth) -> None:
    booth.wait_ready("all 12 cameras streaming from the four hosts")
    session = booth.api.post("/api/sessions", json={"name": "four PCs"}, headers=booth.headers()).json()["id"]
    for position in SESSION:
        booth.hosts.switch(position)  # the operator moved the cube: every host serves it now
        time.sleep(CUBE_PLACED_S)
        response = booth.api.post(f"/api/sessions/{session}/captures", json={"height": int(position[1:3])},
                                  headers=booth.headers())
        assert response.status_code == 201, response.text
        body = response.json()
        assert body["position"] == position and body["source"] == "live"
        assert all(camera["ok"] and camera["frames_kept"] == FRAMES for camera in body["cameras"]), body

    started = booth.api.post(f"/api/sessions/{session}/calibrate", headers=booth.headers())
    assert started.status_code == 202, started.text
    booth.app.state.context.worker.run_burst()
    job = booth.api.get(f"/api/jobs/{started.json()['job_id']}", headers=booth.headers()).json()
    assert job["status"] == "succeeded", job

    served = booth.api.get("/api/extrinsics", headers=booth.headers(Role.READER)).json()
    assert served["version"] == 1 and served["reference_camera"] == booth.booth.reference
    live = {camera["serial"]: np.asarray(camera["T_reference_from_camera"]) for camera in served["cameras"]}
    disk = run_calibration(_subset(booth.recordings, SESSION, booth.data / "from-disk"), "global",
                           workers=2).result.transforms
    truth = load_ground_truth(booth.recordings)
    live_errors, disk_errors = (ground_truth_errors(poses, truth.T_reference_from_camera, booth.booth.reference)
                                for poses in (live, disk))
    print(f"\nlive session: {live_errors.max_rotation_deg:.4f} deg / {live_errors.max_translation_mm:.3f} mm from the "
          f"truth; from disk: {disk_errors.max_rotation_deg:.4f} deg / {disk_errors.max_translation_mm:.3f} mm; "
          f"largest difference {max(_translation_mm(live[s], disk[s]) for s in live):.3f} mm, "
          f"{max(_rotation_deg(live[s], disk[s]) for s in live):.4f} deg")
    assert set(live) == set(disk) == set(booth.booth.serials)
    for serial in live:
        assert _translation_mm(live[serial], disk[serial]) <= POSE_MATCH_MM, serial
        assert _rotation_deg(live[serial], disk[serial]) <= POSE_MATCH_DEG, serial
    assert live_errors.max_translation_mm <= disk_errors.max_translation_mm + ACCURACY_SLACK_MM
    assert live_errors.max_rotation_deg <= disk_errors.max_rotation_deg + ACCURACY_SLACK_DEG


def test_booth_doctor_json_asks_the_service_and_names_every_host(booth: Booth) -> None:
    booth.wait_ready("all cameras streaming")
    done = subprocess.run([sys.executable, "-m", "service.cli", "doctor", "--json", "--url", booth.url,
                           "--window", "3"], capture_output=True, text=True, timeout=DEADLINE_S,
                          env={**os.environ, "BOOTH_TOKEN": booth.operator})

    assert done.returncode in (0, 1), done.stderr
    report = json.loads(done.stdout)
    assert report["source"] == "service" and report["backend"] == "live"
    cameras = {camera["serial"]: camera for camera in report["cameras"]}
    assert set(cameras) == set(booth.booth.serials)
    for index in range(PILLARS):
        for serial in booth.pillar(index):
            camera = cameras[serial]
            assert camera["link"] == "DDS" and camera["host"] == f"pillar-{index + 1}", camera
            assert camera["depth_size"] == camera["color_size"] == "424x240" and camera["col"] == index + 1
            assert 0.5 * FPS <= camera["fps"] <= 1.5 * FPS, camera
            assert camera["fill_rate"] > 0.8 and camera["verdict"] != "fail", camera
    hosts = {host["name"]: host for host in report["hosts"]}
    assert set(hosts) == {f"pillar-{i + 1}" for i in range(PILLARS)}
    for index, host in enumerate(hosts.values()):
        assert host["link"] == "network" and len(host["cameras"]) == 3 and host["verdict"] != "fail", host
        assert host["planned_mb_s"] == pytest.approx(3 * FPS * (424 * 240 * 5) / 1e6, rel=0.01)
        assert abs(host["clock_offset_ms"]) < 500, f"one machine's clock: the offset is latency only ({index})"
    assert report["verdict"] != "fail", report["findings"]


def _capture_losing_a_host(booth: Booth, session: int, lose: Callable[[], None]) -> httpx.Response:
    """A capture request during which ``lose`` takes a host away (LOSS_AFTER_S after the request)."""
    response: list[httpx.Response] = []
    request = threading.Thread(target=lambda: response.append(booth.api.post(
        f"/api/sessions/{session}/captures", json={"height": 1}, headers=booth.headers())))
    request.start()
    time.sleep(LOSS_AFTER_S)
    lose()
    request.join(DEADLINE_S)
    assert response, "the capture request did not return"
    return response[0]


def _positions(booth: Booth, session: int) -> list[str]:
    session_body = booth.api.get(f"/api/sessions/{session}", headers=booth.headers()).json()
    return [position["name"] for position in session_body["positions"]]


def _assert_failed_whole(booth: Booth, session: int, response: httpx.Response, host: str, cameras: list[str],
                         before: list[str]) -> None:
    assert response.status_code == 503, response.text
    detail = response.json()["detail"]
    assert f"host {host} was lost during the capture" in detail and all(serial in detail for serial in cameras)
    assert "nothing of this capture was kept" in detail
    assert _positions(booth, session) == before, "nothing of the capture is recorded"
    folder = booth.data / "sessions" / f"{session:06d}"
    assert sorted(p.name for p in folder.iterdir() if p.is_dir()) == sorted(before), "nor written"
    served = booth.api.get("/api/extrinsics", headers=booth.headers(Role.READER))
    assert served.status_code == 200 and served.json()["version"] == 1, "the extrinsics are served throughout"


def test_a_host_stopped_mid_capture_fails_it_whole_and_is_used_again_once_back(booth: Booth) -> None:
    booth.wait_ready("all cameras streaming")
    session = booth.api.post("/api/sessions", json={}, headers=booth.headers()).json()["id"]
    stopped = booth.pillar(1)

    response = _capture_losing_a_host(booth, session, lambda: booth.hosts.stop(1))
    try:
        _assert_failed_whole(booth, session, response, "pillar-2", stopped, before=[])
        health = booth.cameras()
        assert all(health[serial]["state"] == "ready" for serial in booth.pillar(0)), "the others stream on"
    finally:
        booth.hosts.cont(1)

    booth.wait_ready("the stopped host's cameras streaming again")
    again = booth.api.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=booth.headers())
    assert again.status_code == 201 and all(c["ok"] for c in again.json()["cameras"]), again.text


def test_a_host_killed_mid_capture_fails_it_whole_and_its_restart_is_used_again(booth: Booth) -> None:
    booth.wait_ready("all cameras streaming")
    session = booth.api.post("/api/sessions", json={}, headers=booth.headers()).json()["id"]
    killed = booth.pillar(2)

    response = _capture_losing_a_host(booth, session, lambda: kill_hard(booth.hosts, 2))
    _assert_failed_whole(booth, session, response, "pillar-3", killed, before=[])
    wait_for(lambda: all(booth.cameras()[s]["state"] == "disconnected" for s in killed), "its cameras reported gone")
    assert all("camera host pillar-3" in booth.cameras()[s]["detail"] for s in killed), booth.cameras()

    booth.hosts.restart(2)
    booth.wait_ready("the restarted host's cameras streaming again")
    again = booth.api.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=booth.headers())
    assert again.status_code == 201 and all(c["ok"] for c in again.json()["cameras"]), again.text

"""The API over a playback booth of the quick virtual booth: capture a session, calibrate, publish,
fetch, roll back; idempotent captures, one capture at a time, private previews, events."""

from __future__ import annotations

import json
import shutil
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.metrics import ground_truth_errors
from calibration.rgbd import RGBDFrame
from calibration.transforms import make_transform
from calibration.uncertainty import TARGET_DEG, TARGET_MM
from cameras.booth_config import load_booth_config
from cameras.interface import Burst, Fault, FaultKind, StreamProfile
from cameras.playback import read_recording
from cameras.playback_backend import PlaybackBackend
from cameras.recording_set import load_ground_truth, open_recording_set
from cameras.synth import synthesize
from service.app import create_app
from service.auth import create_token
from service.extrinsics_document import ExtrinsicsDocument
from service.pipeline import booth_feature_params, extract_observations, keep_extractions
from service.publishing import GateVerdict
from service.settings import load_settings
from service.store import Role, Store, open_store

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

QUICK_SEED = 11
HOST = "testserver"
HEIGHTS, CAPTURES_PER_HEIGHT = (1, 2, 3, 4), 2  # the quick booth's protocol
MAX_ROTATION_DEG, MAX_TRANSLATION_MM = 0.3, 3.0  # the global method on the quick booth (issue 5: 0.05 / 1.1)
CALIBRATED_CACHE = "quick-calibrated-service"  # this module's data folder once calibrated, for test_nightly
GATE_WAIT_S = 30.0  # bounded wait for the held capture in the concurrency test
MAX_MEDIAN_DISTANCE_MM = 3.0  # point-to-model median per camera (about 0.7 mm: depth noise)
MAX_CLOUD_POINTS = 30_000  # the merged cloud is subsampled to a bounded size


def quick_recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick booth's recording set, rendered once per test session, with the global method's
    feature extraction kept beside each recording as captures keep theirs (each module that
    calibrates it would otherwise extract the same 96 recordings again)."""
    root = tmp_path_factory.getbasetemp() / f"quick-seed{QUICK_SEED}"
    if not (root / "booth.toml").is_file():
        staging = root.with_name(root.name + ".staging")
        synthesize(staging, scenario="quick", seed=QUICK_SEED)
        recordings = open_recording_set(staging)
        params = booth_feature_params(recordings.booth)
        keep_extractions(recordings, params, extract_observations(recordings, params))
        staging.rename(root)
    return root


class HeldBackend:
    """A playback booth whose captures wait for ``release`` (to hold one capture while another arrives)."""

    def __init__(self, root: Path) -> None:
        self.inner = PlaybackBackend(root)
        self.name, self.booth = self.inner.name, self.inner.booth
        self.entered, self.release = threading.Event(), threading.Event()

    def list_devices(self) -> tuple:
        return self.inner.list_devices()

    def open(self, profile: StreamProfile | None = None) -> None:
        self.inner.open(profile)

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        self.entered.set()
        assert self.release.wait(GATE_WAIT_S)
        return self.inner.capture(height, frames, serials)

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        return self.inner.latest_frame(serial)

    def health(self) -> dict:
        return self.inner.health()

    def close(self) -> None:
        self.inner.close()


@dataclass
class Booth:
    client: TestClient
    operator: dict[str, str]
    reader: dict[str, str]
    recordings: Path
    data: Path
    session: int
    captures: list[dict[str, Any]]
    job: dict[str, Any]


def _service(data: Path, recordings: Path, backend: Any = None) -> tuple[TestClient, dict[str, str], dict[str, str]]:
    store = open_store(data / "booth.db")
    operator, reader = create_token(store, Role.OPERATOR)[1], create_token(store, Role.READER)[1]
    store.close()
    settings = load_settings(data_dir=data, playback_dir=recordings, nightly_cron="", allowed_hosts=[HOST])
    app = create_app(settings, backend=backend, start_worker=False)
    return TestClient(app), {"Authorization": f"Bearer {operator}"}, {"Authorization": f"Bearer {reader}"}


def _keep_for_later(store: Store, data: Path, cache: Path) -> None:
    """A consistent copy of the calibrated data folder (database checkpointed, no writer running)."""
    if not cache.exists():
        store.connection().execute("PRAGMA wal_checkpoint(TRUNCATE)")
        shutil.copytree(data, cache)


@pytest.fixture(scope="module")
def booth(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Booth]:
    recordings = quick_recordings(tmp_path_factory)
    data = tmp_path_factory.mktemp("api")
    client, operator, reader = _service(data, recordings)
    with client:
        created = client.post("/api/sessions", json={"name": "quick"}, headers=operator)
        assert created.status_code == 201
        session = created.json()["id"]
        captures = []
        for height in HEIGHTS:
            for capture in range(1, CAPTURES_PER_HEIGHT + 1):
                response = client.post(f"/api/sessions/{session}/captures", json={"height": height},
                                       headers={**operator, "Idempotency-Key": f"h{height}c{capture}"})
                assert response.status_code == 201, response.text
                captures.append(response.json())
        started = client.post(f"/api/sessions/{session}/calibrate", headers=operator)
        assert started.status_code == 202
        context = client.app.state.context
        context.worker.run_burst()  # the last capture's cube check may still run: the calibration copes
        job = client.get(f"/api/jobs/{started.json()['job_id']}", headers=operator).json()
        context.desk.finish_check()
        _keep_for_later(context.store, data, tmp_path_factory.getbasetemp() / CALIBRATED_CACHE)
        yield Booth(client, operator, reader, recordings, data, session, captures, job)


def test_a_captured_session_calibrates_into_the_first_current_version(booth: Booth) -> None:
    names = [capture["position"] for capture in booth.captures]
    assert names == [f"h{h:02d}-c{c}" for h in HEIGHTS for c in range(1, CAPTURES_PER_HEIGHT + 1)]
    assert all(len(capture["cameras"]) == 12 and all(c["serial"] and c["ok"] for c in capture["cameras"])
               for capture in booth.captures)
    assert booth.job["status"] == "succeeded" and booth.job["version"] == 1 and booth.job["error"] is None

    response = booth.client.get("/api/extrinsics", headers=booth.reader)
    document = ExtrinsicsDocument.model_validate_json(response.text)
    truth = load_ground_truth(booth.recordings)
    errors = ground_truth_errors(document.transforms(), truth.T_reference_from_camera, document.reference_camera)
    assert document.version == 1 and len(document.cameras) == 12 and document.units == "metres"
    assert document.method == "global" and {c.verdict for c in document.cameras} <= {"ok", "weak"}
    truly_off = {e.serial for e in errors.cameras if e.translation_mm > TARGET_MM or e.rotation_deg > TARGET_DEG}
    assert not truly_off & {c.serial for c in document.cameras if c.verdict == "ok"}  # verdicts tell the truth
    assert errors.max_rotation_deg <= MAX_ROTATION_DEG and errors.max_translation_mm <= MAX_TRANSLATION_MM
    assert document.source["session"] == booth.session
    session_folder = booth.data / "sessions" / f"{booth.session:06d}"
    assert len(list(session_folder.glob("h*-c*/*.bag"))) == 96  # re-runnable offline with `booth calibrate`


def test_a_capture_answers_before_its_cube_check_whose_results_follow_in_an_event_and_the_session(
    booth: Booth,
) -> None:
    truth = json.loads((booth.recordings / "ground_truth.json").read_text())["three_face_views"]
    events = [e for e in booth.client.app.state.context.store.events_after(0, 100_000)
              if e.kind in ("capture", "capture_check") and e.data.get("session_id") == booth.session]
    positions = booth.client.get(f"/api/sessions/{booth.session}", headers=booth.operator).json()["positions"]

    # the answer: every camera recorded, its cube check still to come
    assert all(c["checking"] and c["three_faces"] is None for capture in booth.captures for c in capture["cameras"])
    # each capture's check ends (with the cameras' results) before the next capture starts
    order = [(e.kind, e.data.get("status"), e.data["capture_id"]) for e in events if "capture_id" in e.data]
    starts = [capture_id for kind, status, capture_id in order if status == "running"]
    checks = [capture_id for kind, _, capture_id in order if kind == "capture_check"]
    assert checks == starts
    for index, capture_id in enumerate(starts[1:], start=1):
        assert order.index(("capture_check", None, starts[index - 1])) < order.index(("capture", "running", capture_id))
    # the session holds the results: the cameras that really see the cube's 3 faces, and their extraction kept
    session_folder = booth.data / "sessions" / f"{booth.session:06d}"
    for position in positions:
        assert not any(c["checking"] for c in position["cameras"]), position["name"]
        seen = {c["serial"] for c in position["cameras"] if c["three_faces"]}
        # the renderer's set turns each face at least MIN_FACE_COS towards the camera; the check also
        # finds faces seen more obliquely
        assert set(truth[position["name"]]) <= seen, position["name"]
        assert len(list((session_folder / position["name"]).glob("*.features.npz"))) == 12


def test_a_cube_check_the_service_stopped_before_is_ended_at_start_up(tmp_path: Path, booth: Booth) -> None:
    client, operator, _ = _service(tmp_path, booth.recordings)
    with client:
        session = client.post("/api/sessions", headers=operator).json()["id"]
        assert client.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=operator).status_code == 201
        context = client.app.state.context
        context.desk.finish_check()
        position = context.store.positions(session)[0]
        crashed = [{**camera, "checking": True, "three_faces": None, "cube_seen": None} for camera in position.cameras]
        context.store.update_captures(session, position.name, crashed, event={"session_id": session})

        context.desk.recover()

        cameras = client.get(f"/api/sessions/{session}", headers=operator).json()["positions"][0]["cameras"]
        assert all(not c["checking"] and "stopped before this camera's cube check" in c["note"] for c in cameras)
        assert context.store.events_after(0, 100_000)[-1].kind == "capture_check"


def test_the_report_says_what_the_version_was_made_of(booth: Booth) -> None:
    report = booth.client.get("/api/calibrations/1/report", headers=booth.reader).json()

    assert report["version"] == 1 and report["published"] and report["publish_reason"] == "first calibration"
    assert len(report["cameras"]) == 12 and report["uncalibrated"] == []
    assert report["ground_truth"]["max_rotation_deg"] <= MAX_ROTATION_DEG
    assert booth.client.get("/api/calibrations/99/report", headers=booth.reader).status_code == 404


def test_a_repeated_idempotency_key_returns_the_first_capture_and_a_changed_body_is_refused(booth: Booth) -> None:
    first = booth.captures[0]
    repeat = booth.client.post(f"/api/sessions/{booth.session}/captures", json={"height": 1},
                               headers={**booth.operator, "Idempotency-Key": "h1c1"})
    changed = booth.client.post(f"/api/sessions/{booth.session}/captures", json={"height": 2},
                                headers={**booth.operator, "Idempotency-Key": "h1c1"})

    assert repeat.status_code == 201 and repeat.json() == first
    assert changed.status_code == 422 and "different request" in changed.json()["detail"]
    positions = booth.client.get(f"/api/sessions/{booth.session}", headers=booth.operator).json()["positions"]
    assert len(positions) == len(HEIGHTS) * CAPTURES_PER_HEIGHT


def test_etag_if_none_match_and_the_calibmarker_format(booth: Booth) -> None:
    first = booth.client.get("/api/extrinsics", headers=booth.reader)
    again = booth.client.get("/api/extrinsics", headers={**booth.reader, "If-None-Match": first.headers["etag"]})
    marker = booth.client.get("/api/extrinsics?format=calibmarker", headers=booth.reader)

    assert again.status_code == 304 and again.headers["etag"] == first.headers["etag"] and not again.content
    assert marker.text.startswith("numCams=12\nidCam:0=") and marker.headers["etag"] != first.headers["etag"]
    assert booth.client.get("/api/extrinsics/1", headers=booth.reader).text == first.text


def test_a_stored_version_is_activated_diffed_and_rolled_back(booth: Booth) -> None:
    context = booth.client.app.state.context
    current = context.publisher.current().document
    moved = current.model_copy(deep=True)
    pose = np.asarray(moved.cameras[5].T_reference_from_camera) @ make_transform(np.eye(3), [0.0, 0.0, 0.01])
    moved.cameras[5] = moved.cameras[5].model_copy(update={"T_reference_from_camera": pose.tolist()})
    context.publisher.publish(moved, origin="calibrate", verdict=GateVerdict(False, ("held back",)),
                              make_current=False, reason="held back")
    before = booth.client.get("/api/extrinsics", headers=booth.reader)

    activated = booth.client.post("/api/extrinsics/2/activate", headers=booth.operator)
    after = booth.client.get("/api/extrinsics", headers={**booth.reader, "If-None-Match": before.headers["etag"]})
    diff = booth.client.get("/api/extrinsics/diff?a=1&b=2", headers=booth.reader).json()
    history = booth.client.get("/api/extrinsics/history", headers=booth.reader).json()
    rolled_back = booth.client.post("/api/extrinsics/1/activate", headers=booth.operator)

    assert before.json()["version"] == 1
    assert activated.status_code == 200 and after.status_code == 200 and after.json()["version"] == 2
    change = {c["serial"]: c for c in diff["cameras"]}[moved.cameras[5].serial]
    assert change["translation_mm"] == pytest.approx(10.0) and change["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    assert history["count"] == 2 and [v["current"] for v in history["data"]] == [True, False]
    assert rolled_back.status_code == 200
    assert booth.client.get("/api/extrinsics", headers=booth.reader).json()["version"] == 1


def test_events_stream_the_jobs_progress(booth: Booth) -> None:
    text = booth.client.get("/api/events?after=0&follow=false", headers=booth.operator).text

    assert "event: capture" in text and "event: job" in text and "event: version" in text
    assert '"status": "succeeded"' in text and '"stage": "features"' in text


def test_the_booth_says_its_rows_and_the_heights_it_can_serve(booth: Booth) -> None:
    layout = booth.client.get("/api/booth", headers=booth.reader).json()

    assert layout["backend"] == "playback" and layout["heights"] == list(HEIGHTS)
    assert len(layout["rows"]) == 3 and layout["reference"] == layout["rows"][0][0]



def test_cameras_list_with_status_and_a_private_uncached_preview(booth: Booth) -> None:
    files_before = sorted(p for p in booth.data.rglob("*") if p.is_file() and "booth.db" not in p.name)
    cameras = booth.client.get("/api/cameras", headers=booth.operator).json()
    preview = booth.client.get("/api/cameras/213622070102/preview", headers=booth.operator)
    files_after = sorted(p for p in booth.data.rglob("*") if p.is_file() and "booth.db" not in p.name)

    assert cameras["count"] == 12 and {c["state"] for c in cameras["data"]} == {"ready"}
    assert preview.status_code == 200 and preview.headers["content-type"] == "image/jpeg"
    assert preview.content[:3] == b"\xff\xd8\xff" and preview.headers["cache-control"] == "no-store"
    assert preview.headers["x-three-faces"] in ("true", "false") and preview.headers["x-cube-seen"] == "true"
    assert files_before == files_after  # previews are never written to disk
    assert booth.client.get("/api/cameras/000000000000/preview", headers=booth.operator).status_code == 404


def test_an_unchanged_frame_is_not_checked_again(booth: Booth, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.previews  # noqa: PLC0415

    checks: list[str] = []
    real_check = service.previews.check_cube

    def counting_check(frame: Any, *args: Any) -> Any:
        checks.append(frame.serial)
        return real_check(frame, *args)

    monkeypatch.setattr(service.previews, "check_cube", counting_check)
    first = booth.client.get("/api/cameras/213622070103/preview", headers=booth.operator)
    again = booth.client.get("/api/cameras/213622070103/preview", headers=booth.operator)

    assert first.status_code == again.status_code == 200 and again.content == first.content
    assert checks.count("213622070103") <= 1  # at most the first request segments the frame


def test_errors_are_problem_json(booth: Booth) -> None:
    missing = booth.client.get("/api/sessions/999", headers=booth.operator)
    invalid = booth.client.post(f"/api/sessions/{booth.session}/captures", json={"height": 0},
                                headers=booth.operator)
    finished = booth.client.post(f"/api/jobs/{booth.job['id']}/cancel", headers=booth.operator)
    unknown = booth.client.post(f"/api/sessions/{booth.session}/calibrate", json={"method": "magic"},
                                headers=booth.operator)

    assert missing.status_code == 404 and missing.json()["detail"] == "session 999 does not exist"
    assert invalid.status_code == 422 and invalid.json()["detail"].startswith("body.height")
    assert finished.status_code == 409 and "already succeeded" in finished.json()["detail"]
    assert unknown.status_code == 422 and "unknown calibration method 'magic'" in unknown.json()["detail"]
    assert {r.headers["content-type"] for r in (missing, invalid, finished, unknown)} == {"application/problem+json"}
    assert [r.json()["type"] for r in (missing, invalid, finished, unknown)] == [
        "/problems/not-found", "/problems/invalid-request", "/problems/conflict", "/problems/unknown-method"]
    assert unknown.json()["title"] == "Unknown calibration method"


def test_a_booth_without_captures_left_of_a_height_answers_409_naming_it(booth: Booth) -> None:
    exhausted = booth.client.post(f"/api/sessions/{booth.session}/captures", json={"height": 1},
                                  headers=booth.operator)  # the fixture captured both of height 1
    unserved = booth.client.post(f"/api/sessions/{booth.session}/captures", json={"height": 7},
                                 headers=booth.operator)

    for response in (exhausted, unserved):
        assert response.status_code == 409, response.text
        assert response.json()["type"] == "/problems/height-unavailable"
    assert "all 2 captures of height 1 are used" in exhausted.json()["detail"]
    assert "capture of height 7: this booth serves heights 1, 2, 3, 4" in unserved.json()["detail"]


def test_every_problem_type_is_documented_and_declared(booth: Booth) -> None:
    from service.problem_types import PROBLEM_TYPES  # noqa: PLC0415

    capture = booth.client.get("/openapi.json").json()["paths"]["/api/sessions/{session_id}/captures"]["post"]
    declared = capture["responses"]["409"]["content"]["application/problem+json"]["schema"]["properties"]["type"]
    assert "/problems/capture-busy" in capture["responses"]["409"]["description"]
    for kind in PROBLEM_TYPES:
        page = booth.client.get(kind.uri)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert kind.title in page.text and str(kind.status) in page.text
        assert kind.uri in declared["enum"]
    index = booth.client.get("/problems")
    assert index.status_code == 200 and all(kind.uri in index.text for kind in PROBLEM_TYPES)
    assert booth.client.get("/problems/no-such-kind").status_code == 404


def test_a_queued_job_is_cancelled_at_once(booth: Booth) -> None:
    job_id = booth.client.post(f"/api/sessions/{booth.session}/calibrate", headers=booth.operator).json()["job_id"]

    cancelled = booth.client.post(f"/api/jobs/{job_id}/cancel", headers=booth.operator).json()

    assert cancelled["status"] == "cancelled" and cancelled["version"] is None
    assert booth.client.app.state.context.worker.run_burst() == []  # nothing left to run


def test_two_simultaneous_captures_one_runs_the_other_gets_409_naming_it(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    backend = HeldBackend(quick_recordings(tmp_path_factory))
    client, operator, _ = _service(tmp_path, backend.inner.root, backend)
    with client, ThreadPoolExecutor(max_workers=1) as pool:
        session = client.post("/api/sessions", headers=operator).json()["id"]
        first = pool.submit(client.post, f"/api/sessions/{session}/captures", json={"height": 1}, headers=operator)
        assert backend.entered.wait(GATE_WAIT_S)
        second = client.post(f"/api/sessions/{session}/captures", json={"height": 2}, headers=operator)
        backend.release.set()
        first_response = first.result(timeout=GATE_WAIT_S)

    assert first_response.status_code == 201 and first_response.json()["position"] == "h01-c1"
    assert second.status_code == 409
    assert second.json()["detail"].startswith(f"a capture of height 1 for session {session} is running")


def test_the_result_views_histograms_and_cloud_come_with_the_version(booth: Booth) -> None:
    document = booth.client.get("/api/extrinsics/1", headers=booth.reader).json()
    residuals = booth.client.get("/api/calibrations/1/residuals", headers=booth.reader)
    cloud = booth.client.get("/api/calibrations/1/cloud", headers=booth.reader)
    report = booth.client.get("/api/calibrations/1/report", headers=booth.reader).json()

    assert residuals.status_code == 200 and cloud.status_code == 200
    edges = residuals.json()["bin_edges_mm"]
    cameras = residuals.json()["cameras"]
    assert edges[0] == 0.0 and np.all(np.diff(edges) > 0)
    assert [c["serial"] for c in cameras] == [c["serial"] for c in document["cameras"]]  # every calibrated camera
    for camera in cameras:
        assert len(camera["counts"]) == len(edges) - 1 and sum(camera["counts"]) == camera["points"] > 0
        assert 0 < camera["median_mm"] < MAX_MEDIAN_DISTANCE_MM and camera["median_mm"] <= camera["p95_mm"]
        assert camera["observations"] == len(HEIGHTS) * CAPTURES_PER_HEIGHT
    body = cloud.json()
    assert body["frame"] == "reference" and body["units"] == "metres"
    assert 0 < len(body["positions"]) == len(body["colours"]) <= MAX_CLOUD_POINTS
    assert {tuple(c["colour"]) for c in body["cameras"]} == {tuple(c) for c in body["colours"]}
    assert len(body["cameras"]) == 12
    centre = np.mean(body["positions"], axis=0)  # the cube clouds sit between the cameras
    poses = np.array([c["T_reference_from_camera"] for c in document["cameras"]])
    assert np.linalg.norm(centre - poses[:, :3, 3].mean(axis=0)) < 1.0
    assert cloud.headers["cache-control"] == "no-store" and residuals.headers["cache-control"] == "no-cache"
    assert "residuals" not in report and "cloud" not in report and report["stage_times_s"]["result_views"] > 0
    for view in ("residuals", "cloud"):
        assert booth.client.get(f"/api/calibrations/99/{view}", headers=booth.reader).status_code == 404


# -- every capture ends with an event; live previews never make a capture fail ---------------------

LIVE_FRAME_S = 0.02  # what reading a live camera's newest frame from the camera process takes
PREVIEW_POLL_S = 0.05  # each poller's pause between two previews (the page refreshes about once a second)
CAPTURES_WHILE_POLLING = 3


def _capture_events(client: TestClient, operator: dict[str, str]) -> list[dict[str, Any]]:
    text = client.get("/api/events?after=0&follow=false", headers=operator).text
    events = [json.loads(line.removeprefix("data: ")) for line in text.splitlines() if line.startswith("data: ")]
    return [event["data"] for event in events if event["kind"] == "capture"]


def test_every_started_capture_ends_with_an_event_also_when_it_fails(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    recordings = quick_recordings(tmp_path_factory)
    serials = load_booth_config(recordings / "booth.toml").serials
    unplugged = PlaybackBackend(recordings, faults=[Fault(serial, FaultKind.MISSING, until_capture=2)
                                                    for serial in serials])
    client, operator, _ = _service(tmp_path, recordings, unplugged)
    with client:
        session = client.post("/api/sessions", headers=operator).json()["id"]
        failed = client.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=operator)
        done = client.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=operator)
        events = _capture_events(client, operator)

    assert failed.status_code == 503 and done.status_code == 201
    assert [event["status"] for event in events] == ["running", "failed", "running", "done"]
    first, second = events[:2], events[2:]
    assert first[0]["capture_id"] == first[1]["capture_id"] != second[0]["capture_id"] == second[1]["capture_id"]
    assert first[1]["error"] == failed.json()["detail"]
    assert f"{serials[0]}, {serials[1]}" in first[1]["error"] and first[1]["error"].count("not connected") == 1
    assert second[1]["position"] == done.json()["position"] == "h01-c1" and second[1]["written"] == 12


class LiveLikeBooth:
    """A playback booth under the live backend's name, so previews take the live path: each reads
    the camera's newest streamed frame, as from the live camera process's ring buffer."""

    name = "live"

    def __init__(self, root: Path) -> None:
        self.inner = PlaybackBackend(root)
        self.booth = self.inner.booth
        self.frames = {path.stem: read_recording(path).frames()[0] for path in sorted((root / "h01-c1").glob("*.bag"))}

    def list_devices(self) -> tuple:
        return self.inner.list_devices()

    def open(self, profile: StreamProfile | None = None) -> None:
        self.inner.open(profile)

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        return self.inner.capture(height, frames, serials)

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        time.sleep(LIVE_FRAME_S)
        return self.frames.get(serial)

    def health(self) -> dict:
        return self.inner.health()

    def close(self) -> None:
        self.inner.close()


def test_live_previews_polled_during_captures_never_make_a_capture_fail(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    backend = LiveLikeBooth(quick_recordings(tmp_path_factory))
    client, operator, _ = _service(tmp_path, backend.inner.root, backend)
    previews: list[tuple[int, dict[str, str], float, float]] = []  # status, headers, asked s, answered s
    lock, stop, polling = threading.Lock(), threading.Event(), threading.Event()

    def poll(serial: str) -> None:
        while not stop.is_set():
            asked = time.monotonic()
            response = client.get(f"/api/cameras/{serial}/preview", headers=operator)
            with lock:
                previews.append((response.status_code, dict(response.headers), asked, time.monotonic()))
            polling.set()
            stop.wait(PREVIEW_POLL_S)

    with client:
        session = client.post("/api/sessions", headers=operator).json()["id"]
        pollers = [threading.Thread(target=poll, args=(serial,)) for serial in backend.booth.serials]
        for poller in pollers:
            poller.start()
        captures, windows = [], []
        try:
            assert polling.wait(GATE_WAIT_S)
            for height in range(1, CAPTURES_WHILE_POLLING + 1):
                started = time.monotonic()
                captures.append(client.post(f"/api/sessions/{session}/captures", json={"height": height},
                                            headers=operator))
                windows.append((started, time.monotonic()))
        finally:
            stop.set()
            for poller in pollers:
                poller.join(GATE_WAIT_S)

    assert [c.status_code for c in captures] == [201] * CAPTURES_WHILE_POLLING, [c.text for c in captures]
    assert {status for status, *_ in previews} == {200}, "a preview never waits for, nor is refused by, a capture"
    assert all(h["cache-control"] == "no-store" for status, h, *_ in previews if status == 200)
    for start_s, end_s in windows:  # previews were answered while each capture ran
        assert any(asked < end_s and answered > start_s for _, _, asked, answered in previews)

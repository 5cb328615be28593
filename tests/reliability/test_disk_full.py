"""Disk full: a capture is refused (507 Insufficient Storage, naming the folder, the free and the
needed bytes) before the data folder's disk is full, and a write that runs out of space anyway
(ENOSPC) abandons the whole capture: its files are removed, the store is unchanged and the error
names the camera and the file. Either way everything stored before (captures, versions, the
current calibration, the database) is intact, and the next capture succeeds once there is space.

The service runs over the playback booth of the quick virtual booth, on a real size-limited disk
(a tmpfs mounted for the test, when the tests run as root and may mount) and, always, on the normal
disk with the space check's threshold or the recording writer's ENOSPC injected at the boundary.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import shutil
import sqlite3
import subprocess
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

import cameras.capture
from calibration.rgbd import RGBDFrame
from cameras.interface import Burst, CameraBackend, StreamProfile
from cameras.isolation import IsolatedPool
from cameras.playback_backend import PlaybackBackend
from cameras.recording import Recording
from service.app import create_app
from service.auth import create_token
from service.context import ServiceContext
from service.publishing import GateVerdict
from service.settings import load_settings
from service.store import Role, open_store
from tests.service.test_worker import truth_document

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

HOST = "testserver"
HEIGHTS = (1, 2, 3, 4, 1, 2, 3, 4)  # the quick booth's eight captures, in the order they are asked for
MIB = 2**20
SMALL_DISK_BYTES = 128 * MIB  # the tmpfs: the quick booth's capture is ~6 MiB, its estimate ~96 MiB
SMALL_DISK_RESERVE_BYTES = 16 * MIB  # min_free_bytes on it: a few captures fit, then the check refuses
GROWN_DISK_BYTES = 256 * MIB  # the tmpfs after "freeing space"
LEFT_BY_THE_NEIGHBOUR_BYTES = 256 * 1024  # what another process leaves free when it fills the disk
FAILING_CAMERA = 5  # the ENOSPC-injected write: this many recordings are written first


@dataclass
class Service:
    client: TestClient
    operator: dict[str, str]
    reader: dict[str, str]
    data: Path
    session: int

    @property
    def context(self) -> ServiceContext:
        return self.client.app.state.context

    @property
    def session_folder(self) -> Path:
        return self.data / "sessions" / f"{self.session:06d}"

    def capture(self, height: int) -> httpx.Response:
        """POST a capture; returns once its cube check, which writes beside its files, has ended."""
        response = self.client.post(f"/api/sessions/{self.session}/captures", json={"height": height},
                                    headers=self.operator)
        self.context.desk.finish_check()
        return response

    def capture_events(self) -> list[dict[str, Any]]:
        return [e.data for e in self.context.store.events_after(0, 100_000) if e.kind == "capture"]


@contextlib.contextmanager
def running_service(data: Path, backend: CameraBackend, recordings: Path, **settings: Any) -> Iterator[Service]:
    """The service over ``backend`` with a session and a current calibration (the set's truth)."""
    store = open_store(data / "booth.db")
    operator, reader = create_token(store, Role.OPERATOR)[1], create_token(store, Role.READER)[1]
    store.close()
    app = create_app(load_settings(data_dir=data, nightly_cron="", allowed_hosts=[HOST], **settings), backend=backend,
                     start_worker=False)
    with TestClient(app) as client:
        headers = {"Authorization": f"Bearer {operator}"}
        session = client.post("/api/sessions", headers=headers).json()["id"]
        client.app.state.context.publisher.publish(truth_document(recordings), origin="calibrate",
                                                   verdict=GateVerdict(True, ()), make_current=True,
                                                   reason="first calibration")
        yield Service(client, headers, {"Authorization": f"Bearer {reader}"}, data, session)


def stored(service: Service) -> dict[str, Any]:
    """Everything already stored: every file's SHA-256, the positions, the current extrinsics."""
    files = {str(path.relative_to(service.data)): hashlib.sha256(path.read_bytes()).hexdigest()
             for folder in (service.data / "sessions", service.data / "versions")
             for path in sorted(folder.rglob("*")) if path.is_file()}
    positions = [(p.name, len(p.cameras)) for p in service.context.store.positions(service.session)]
    current = service.client.get("/api/extrinsics", headers=service.reader)
    assert current.status_code == 200
    return {"files": files, "positions": positions, "current": (current.headers["etag"], current.text)}


def assert_intact(service: Service, before: dict[str, Any]) -> None:
    assert stored(service) == before
    connection = sqlite3.connect(service.data / "booth.db")
    try:
        assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        connection.close()
    service.context.publisher.load(service.context.store.current().version)  # matches its SHA-256
    hidden = [p.name for p in service.session_folder.rglob(".*")]
    assert hidden == [], f"the abandoned capture left {hidden}"


def assert_ended_failed(service: Service, words: str) -> None:
    """The last capture started and ended as failed, with ``words`` in its reason."""
    start, end = service.capture_events()[-2:]
    assert start["status"] == "running" and end["status"] == "failed"
    assert end["capture_id"] == start["capture_id"] and words in end["error"]


class DiskFillingBooth:
    """A playback booth beside a neighbour who, when ``fill`` is set, fills the disk right after the
    service's space check passed (when the burst starts), leaving only a few hundred KiB."""

    def __init__(self, inner: PlaybackBackend, ballast: Path) -> None:
        self.inner, self.ballast = inner, ballast
        self.name, self.booth = inner.name, inner.booth
        self.fill = False

    def list_devices(self) -> tuple:
        return self.inner.list_devices()

    def open(self, profile: StreamProfile | None = None) -> None:
        self.inner.open(profile)

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        if self.fill:
            size = shutil.disk_usage(self.ballast.parent).free - LEFT_BY_THE_NEIGHBOUR_BYTES
            with self.ballast.open("wb") as handle:
                os.posix_fallocate(handle.fileno(), 0, size)
        return self.inner.capture(height, frames, serials)

    def latest_frame(self, serial: str) -> RGBDFrame | None:
        return self.inner.latest_frame(serial)

    def health(self) -> dict:
        return self.inner.health()

    def close(self) -> None:
        self.inner.close()


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 128 MiB tmpfs, mounted for the test (root only, where mounting is permitted)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a size-limited tmpfs needs root and mount(8)")
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={SMALL_DISK_BYTES}", "tmpfs", str(mount_point)],
                             capture_output=True, text=True, check=False)
    if mounted.returncode != 0:
        pytest.skip(f"mounting a tmpfs is not permitted here: {mounted.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=True)


def test_on_a_small_disk_captures_are_refused_before_it_is_full_and_resume_when_it_grows(
    small_disk: Path, recordings: Path, read_pool: IsolatedPool
) -> None:
    data = small_disk / "data"
    backend = PlaybackBackend(recordings, pool=read_pool)
    with running_service(data, backend, recordings, min_free_bytes=SMALL_DISK_RESERVE_BYTES) as service:
        statuses, before = [], stored(service)
        for height in HEIGHTS:
            response = service.capture(height)
            statuses.append(response.status_code)
            if response.status_code != 201:
                break
            before = stored(service)
        free_at_refusal = shutil.disk_usage(small_disk).free

        assert statuses[-1] == 507 and set(statuses[:-1]) == {201} and len(statuses) >= 2, statuses
        problem = response.json()
        assert response.headers["content-type"] == "application/problem+json"
        assert problem["folder"] == str(service.session_folder) and str(service.session_folder) in problem["detail"]
        assert problem["free_bytes"] < problem["needed_bytes"] and str(problem["needed_bytes"]) in problem["detail"]
        assert problem["needed_bytes"] > SMALL_DISK_RESERVE_BYTES
        assert free_at_refusal > SMALL_DISK_RESERVE_BYTES  # refused well before the disk was full
        assert_intact(service, before)
        assert_ended_failed(service, "capture refused")

        subprocess.run(["mount", "-o", f"remount,size={GROWN_DISK_BYTES}", str(small_disk)], check=True)
        assert service.capture(HEIGHTS[len(statuses) - 1]).status_code == 201


def test_a_disk_filled_by_another_process_mid_capture_abandons_the_capture_cleanly(
    small_disk: Path, recordings: Path, read_pool: IsolatedPool
) -> None:
    data = small_disk / "data"
    backend = DiskFillingBooth(PlaybackBackend(recordings, pool=read_pool), small_disk / "neighbour.bin")
    with running_service(data, backend, recordings, min_free_bytes=0) as service:
        assert service.capture(1).status_code == 201
        before = stored(service)
        backend.fill = True

        response = service.capture(2)

        backend.ballast.unlink()
        backend.fill = False
        assert response.status_code == 507, response.text
        detail = response.json()["detail"]
        assert "No space left on device" in detail and "the capture was abandoned" in detail
        assert any(f"camera {serial}: writing {service.session_folder}" in detail for serial in backend.booth.serials)
        assert_intact(service, before)
        assert_ended_failed(service, "No space left on device")
        assert service.capture(2).status_code == 201


def test_a_capture_is_refused_with_507_when_the_disk_keeps_less_than_min_free_bytes(
    tmp_path: Path, recordings: Path, read_pool: IsolatedPool
) -> None:
    backend = PlaybackBackend(recordings, pool=read_pool)
    free = shutil.disk_usage(tmp_path).free
    with running_service(tmp_path / "data", backend, recordings, min_free_bytes=free) as service:
        before = stored(service)

        response = service.capture(1)

        assert response.status_code == 507
        problem = response.json()
        assert problem["folder"] == str(service.session_folder)
        assert problem["needed_bytes"] > free >= problem["free_bytes"] > 0
        assert f"has {problem['free_bytes']} bytes free, a capture needs {problem['needed_bytes']}" in problem["detail"]
        assert_intact(service, before)
        assert_ended_failed(service, "capture refused")
        service.context.desk.min_free_bytes = 0
        assert service.capture(1).status_code == 201  # nothing was consumed: the same capture is served


def test_enospc_while_writing_a_recording_abandons_the_capture_and_names_camera_and_file(
    tmp_path: Path, recordings: Path, read_pool: IsolatedPool, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_write_bag = cameras.capture.write_bag
    written: list[str] = []
    lock = threading.Lock()

    def write_until_the_disk_is_full(path: Path, recording: Recording) -> None:
        with lock:
            full = len(written) >= FAILING_CAMERA
            written.append(recording.serial)
        if not full:
            real_write_bag(path, recording)
            return
        path.write_bytes(b"the first half of a recording")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    backend = PlaybackBackend(recordings, pool=read_pool)
    with running_service(tmp_path / "data", backend, recordings, min_free_bytes=0) as service:
        assert service.capture(1).status_code == 201
        before = stored(service)
        written.clear()
        monkeypatch.setattr(cameras.capture, "write_bag", write_until_the_disk_is_full)

        response = service.capture(2)

        monkeypatch.undo()
        assert response.status_code == 507, response.text
        problem = response.json()
        failed = written[FAILING_CAMERA]
        assert f"camera {failed}: writing {service.session_folder}" in problem["detail"]
        assert f"{failed}.bag" in problem["detail"] and "No space left on device" in problem["detail"]
        assert problem["folder"] == str(service.session_folder) and problem["needed_bytes"] is None
        assert_intact(service, before)
        assert_ended_failed(service, "No space left on device")
        assert service.capture(2).status_code == 201


def full_database_error() -> sqlite3.OperationalError:
    """SQLite's own "database or disk is full" (SQLITE_FULL), from a database allowed two pages."""
    scratch = sqlite3.connect(":memory:")
    try:
        scratch.execute("CREATE TABLE filler (data BLOB)")
        scratch.execute("PRAGMA max_page_count = 2")
        scratch.execute("INSERT INTO filler VALUES (randomblob(65536))")
    except sqlite3.OperationalError as error:
        assert error.sqlite_errorcode == sqlite3.SQLITE_FULL
        return error
    finally:
        scratch.close()
    raise AssertionError("SQLite accepted 64 KiB into two pages")


def test_a_full_database_removes_the_captures_files_and_answers_507(
    tmp_path: Path, recordings: Path, read_pool: IsolatedPool, monkeypatch: pytest.MonkeyPatch
) -> None:
    backend = PlaybackBackend(recordings, pool=read_pool)
    with running_service(tmp_path / "data", backend, recordings, min_free_bytes=0) as service:
        store = service.context.store
        before = stored(service)
        full = full_database_error()

        def refuse(*args: Any, **kwargs: Any) -> None:
            raise full

        monkeypatch.setattr(store, "add_position", refuse)  # the commit that records the capture finds the disk full

        response = service.capture(1)

        monkeypatch.undo()
        assert response.status_code == 507, response.text
        detail = response.json()["detail"]
        assert f"the database {store.path} is full" in detail and "the capture's files were removed" in detail
        assert_intact(service, before)
        assert_ended_failed(service, "is full")
        assert service.capture(1).json()["position"] == "h01-c1"  # the name stayed free


def test_a_write_transaction_that_fills_the_database_fails_with_sqlite_full_and_leaves_nothing(
    tmp_path: Path,
) -> None:
    store = open_store(tmp_path / "booth.db")
    try:
        session = store.create_session("full", "full disk")
        connection = store.connection()
        pages = connection.execute("PRAGMA page_count").fetchone()[0]
        connection.execute(f"PRAGMA max_page_count = {pages}")
        cameras = [{"serial": f"2136220701{index:02d}", "ok": True, "note": "n" * 400} for index in range(12)]

        with pytest.raises(sqlite3.OperationalError) as caught:
            store.add_position(session.id, "h01-c1", 1, 1, cameras, event={"status": "done"})

        assert caught.value.sqlite_errorcode == sqlite3.SQLITE_FULL  # not masked by a failed ROLLBACK
        assert store.positions(session.id) == [] and store.events_after(0, 10) == []
        connection.execute("PRAGMA max_page_count = 1073741823")
        assert store.add_position(session.id, "h01-c1", 1, 1, cameras).name == "h01-c1"
    finally:
        store.close()

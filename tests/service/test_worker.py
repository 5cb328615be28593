"""The worker: burst mode, failures as data, cancel, crashes of the job process, serving, and SIGKILL
of the worker process mid-job and mid-publish (a real subprocess) leaving a consistent store."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from cameras.recording_set import load_ground_truth
from service.exports import write_text_atomically
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import GateVerdict, Publisher
from service.store import JobRecord, JobStatus, Store, open_store
from service.worker import (
    CRASH_REASON,
    CalibrateHandler,
    JobContext,
    JobOutcome,
    JobSpec,
    Worker,
    WorkerConfig,
)
from tests.service.test_api import quick_recordings

QUICK_SEED = 11
KILL_WAIT_S = 120.0  # bounded wait for the subprocess to reach the point where it is killed
POLL_S = 0.05  # a tiny wait between looks at the database
SERVE_WAIT_S = 60.0
REPO = Path(__file__).resolve().parents[2]


def truth_document(recordings: Path) -> ExtrinsicsDocument:
    """A valid extrinsics document: the recording set's exact poses."""
    truth = load_ground_truth(recordings)
    rows = json.loads((recordings / "ground_truth.json").read_text())["rows"]
    cameras = [CameraExtrinsics(serial=serial, row=r, col=c, T_reference_from_camera=truth.T_reference_from_camera[
        serial].tolist(), observations=1) for r, row in enumerate(rows, 1) for c, serial in enumerate(row, 1)]
    return ExtrinsicsDocument(created_at="2026-12-12T03:00:00Z", reference_camera=truth.reference_camera,
                              method="truth", cameras=cameras)


# -- job kinds for these tests (they run in the job process, imported from this module) -----------


class InstantHandler:
    """Returns a ready document at once (the recording set's truth) and publishes it."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        context.stage("instant")
        return JobOutcome(truth_document(Path(spec.job.params["recordings"])).model_dump_json())

    def finish(self, job: JobRecord, outcome: JobOutcome, worker: Worker) -> None:
        document = ExtrinsicsDocument.model_validate_json(outcome.document_json or "")
        worker.publish_for_job(job, document, GateVerdict(True, ()), True, "instant", {}, origin="calibrate")

    def ended(self, job: JobRecord, status: JobStatus, error: str | None, worker: Worker) -> None:
        pass


class StallingHandler(InstantHandler):
    """Reports progress, then works (waits) until it is killed or a bounded time passes."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        for done in range(1, 4):
            context.progress("stalling", done, 100)
        deadline = time.monotonic() + KILL_WAIT_S
        while time.monotonic() < deadline:
            context.check_cancel()
            time.sleep(POLL_S)
        return super().run(spec, context)


class CrashingHandler(InstantHandler):
    """The job process dies (as a segfault in librealsense would take it)."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        os._exit(1)


HANDLERS = {"calibrate": CalibrateHandler(), "instant": InstantHandler(), "stalling": StallingHandler(),
            "crashing": CrashingHandler()}


def make_worker(data: Path, writer: object = None) -> Worker:
    store = open_store(data / "booth.db")
    publisher = Publisher(store, data / "versions", **({"writer": writer} if writer else {}))
    config = WorkerConfig(database=data / "booth.db", versions_dir=data / "versions", sessions_dir=data / "sessions")
    return Worker(store, publisher, config, HANDLERS)


def session_with(store: Store, data: Path, recordings: Path, positions: tuple[str, ...]) -> int:
    session = store.create_session("full", "subset")
    folder = data / "sessions" / session.folder
    folder.mkdir(parents=True)
    shutil.copy(recordings / "booth.toml", folder / "booth.toml")
    for position in positions:
        shutil.copytree(recordings / position, folder / position)
    return session.id


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return quick_recordings(tmp_path_factory)


@pytest.fixture
def worker(tmp_path: Path) -> Iterator[Worker]:
    made = make_worker(tmp_path)
    yield made
    made.close()
    made.store.close()


def test_burst_mode_runs_the_queue_dry_and_a_failed_job_is_data(worker: Worker, recordings: Path,
                                                                tmp_path: Path) -> None:
    store = worker.store
    good = store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
    empty = store.enqueue_job("calibrate", session_with(store, tmp_path, recordings, ()), "paper")
    dropped = store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
    store.request_cancel(dropped.id)
    after = store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})

    finished = worker.run_burst()

    assert [(job.id, job.status) for job in finished] == [
        (good.id, "succeeded"), (empty.id, "failed"), (after.id, "succeeded")]
    assert [job.version for job in finished] == [1, None, 2] and store.current().version == 2
    assert "no position folders" in (finished[1].error or "")  # the calibration's own error, as data
    assert store.job(dropped.id).status == "cancelled"
    events = [e.data for e in store.events_after(0, 1000) if e.kind == "job" and e.data["job_id"] == good.id]
    assert [e["status"] for e in events][-1] == "succeeded" and any(e.get("stage") == "instant" for e in events)
    assert worker.run_burst() == []


def test_a_cancel_seen_at_the_first_check_point_cancels_the_job(worker: Worker, recordings: Path) -> None:
    job = worker.store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
    claimed = worker.claim()
    assert claimed is not None and claimed.id == job.id
    worker.store.request_cancel(job.id)

    ended = worker.finish(claimed, worker.submit(claimed).result())

    assert ended.status == JobStatus.CANCELLED and ended.version is None and worker.store.current() is None


def test_a_crashed_job_process_fails_its_job_and_the_next_job_runs(worker: Worker, recordings: Path) -> None:
    crash = worker.store.enqueue_job("crashing", None, "paper")
    after = worker.store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})

    finished = worker.run_burst()

    assert [(job.id, job.status) for job in finished] == [(crash.id, "failed"), (after.id, "succeeded")]
    assert finished[0].error == "the job process crashed"


def test_a_serving_worker_runs_a_job_queued_while_it_waits(worker: Worker, recordings: Path) -> None:
    async def scenario() -> JobRecord:
        stop = asyncio.Event()
        task = asyncio.create_task(worker.run(stop))
        await asyncio.sleep(0)
        job = worker.store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
        worker.wake()
        deadline = time.monotonic() + SERVE_WAIT_S
        while worker.store.job(job.id).status != JobStatus.SUCCEEDED and time.monotonic() < deadline:
            await asyncio.sleep(POLL_S)
        stop.set()
        await asyncio.wait_for(task, SERVE_WAIT_S)
        return worker.store.job(job.id)

    assert asyncio.run(scenario()).status == JobStatus.SUCCEEDED


def test_a_running_job_stops_at_its_next_check_when_cancelled(worker: Worker, recordings: Path) -> None:
    async def scenario() -> JobRecord:
        stop = asyncio.Event()
        task = asyncio.create_task(worker.run(stop))
        job = worker.store.enqueue_job("stalling", None, "paper", {"recordings": str(recordings)})
        worker.wake()
        deadline = time.monotonic() + SERVE_WAIT_S
        while worker.store.job(job.id).stage != "stalling" and time.monotonic() < deadline:
            await asyncio.sleep(POLL_S)
        worker.store.request_cancel(job.id)
        while worker.store.job(job.id).status == JobStatus.RUNNING and time.monotonic() < deadline:
            await asyncio.sleep(POLL_S)
        stop.set()
        await asyncio.wait_for(task, SERVE_WAIT_S)
        return worker.store.job(job.id)

    ended = asyncio.run(scenario())
    assert ended.status == JobStatus.CANCELLED and ended.version is None and worker.store.current() is None


# -- SIGKILL of the worker process -----------------------------------------------------------------


def _hold_the_rename(path: Path, text: str) -> None:
    """Write the version file's temp copy, leave a marker, and stall before the rename (until killed)."""
    if not path.name.startswith("extrinsics-"):
        write_text_atomically(path, text)
        return
    path.with_name(f".{path.name}.tmp-held").write_text(text, encoding="utf-8")
    (path.parent.parent / f"writing-{path.name}").touch()  # the database is locked by this transaction
    time.sleep(KILL_WAIT_S)
    write_text_atomically(path, text)


def serve_until_killed(data: str, hold_publish: str) -> None:
    """Subprocess entry point: a worker in burst mode on ``data``."""
    worker = make_worker(Path(data), _hold_the_rename if hold_publish == "1" else None)
    worker.run_burst()


def _run_and_kill(data: Path, hold_publish: bool, reached: Callable[[Store], bool]) -> None:
    code = f"from tests.service.test_worker import serve_until_killed; serve_until_killed({str(data)!r}, " \
           f"{'1' if hold_publish else '0'!r})"
    process = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, start_new_session=True)
    store = Store(data / "booth.db")
    try:
        deadline = time.monotonic() + KILL_WAIT_S
        while not reached(store):
            assert process.poll() is None and time.monotonic() < deadline, "the worker never got there"
            time.sleep(POLL_S)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the worker, its job process and their children, at once
        process.wait()
        store.close()
    deadline = time.monotonic() + KILL_WAIT_S
    while group_members(process.pid) and time.monotonic() < deadline:
        time.sleep(POLL_S)
    assert group_members(process.pid) == [], "processes of the killed worker survived"


def group_members(group: int) -> list[int]:
    """Live (non-zombie) processes in a process group."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            members.append(int(stat.parent.name))
    return members


def _assert_consistent_with_v1_current(data: Path) -> None:
    connection = sqlite3.connect(data / "booth.db")
    assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    connection.close()
    worker = make_worker(data)
    try:
        assert worker.publisher.current().record.version == 1  # loads and matches its SHA-256
        assert [v.version for v in worker.store.versions()] == [1]
        [job] = [j for j in worker.store.jobs() if j.status == JobStatus.RUNNING]
        assert job.status == JobStatus.RUNNING
        assert worker.recover() == [job.id]
        recovered = worker.store.job(job.id)
        assert recovered.status == JobStatus.FAILED and recovered.error == CRASH_REASON
    finally:
        worker.store.close()


def _with_v1_current(data: Path, recordings: Path) -> None:
    worker = make_worker(data)
    worker.store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
    assert worker.run_burst()[0].version == 1
    worker.close()
    worker.store.close()


def test_sigkill_mid_job_leaves_a_consistent_store_and_the_current_version(tmp_path: Path, recordings: Path) -> None:
    _with_v1_current(tmp_path, recordings)
    store = open_store(tmp_path / "booth.db")
    store.enqueue_job("stalling", None, "paper", {"recordings": str(recordings)})
    store.close()

    _run_and_kill(tmp_path, hold_publish=False, reached=lambda store: any(
        e.data.get("stage") == "stalling" for e in store.events_after(0, 1000)))

    _assert_consistent_with_v1_current(tmp_path)


def test_sigkill_mid_publish_never_half_publishes(tmp_path: Path, recordings: Path) -> None:
    _with_v1_current(tmp_path, recordings)
    store = open_store(tmp_path / "booth.db")
    store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
    store.close()

    _run_and_kill(tmp_path, hold_publish=True,
                  reached=lambda _store: (tmp_path / "writing-extrinsics-v000002.json").exists())

    leftovers = sorted(p.name for p in (tmp_path / "versions").iterdir())
    assert "extrinsics-v000002.json" not in leftovers  # only a temp file was left, referenced by nothing
    connection = sqlite3.connect(tmp_path / "booth.db")
    assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    connection.close()
    worker = make_worker(tmp_path)
    try:
        assert worker.publisher.current().record.version == 1 and len(worker.store.versions()) == 1
        [held] = [j for j in worker.store.jobs() if j.status == JobStatus.RUNNING]
        assert worker.recover() == [held.id]
        worker.store.enqueue_job("instant", None, "paper", {"recordings": str(recordings)})
        assert worker.run_burst()[0].version == 2  # the number is reused, the stray temp file is harmless
        assert worker.publisher.current().record.version == 2
    finally:
        worker.close()
        worker.store.close()

"""The job worker: jobs are rows, claimed atomically; each runs in a job process, never on the event loop.

A job kind is a ``JobHandler``: ``run`` computes in the job process (a one-process spawn pool; the
calibration inside fans out to its own feature-extraction processes) and returns a picklable
``JobOutcome``; ``finish`` publishes it back in the worker, inside the same transaction that marks
the job finished, and only if the job still holds its lease. Progress and cancellation go through
the database, so they work across processes: the job process writes progress events and checks
the cancel request between stages (and between observations). A failed job is data (status
``failed`` with the error), the worker keeps running. ``run_burst`` works until the queue is empty,
for deterministic tests and ``booth recalibrate``; ``run`` serves forever. At start-up ``recover``
marks jobs that a crash left running as failed, with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sqlite3
import time
import traceback
import uuid
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

from calibration.errors import CalibrationError
from calibration.metrics import ground_truth_errors
from cameras.errors import CameraError
from cameras.recording_set import GROUND_TRUTH_FILE, load_ground_truth, open_recording_set
from service.calibration_views import calibration_views
from service.extrinsics_document import ExtrinsicsDocument, document_from_result
from service.logs import configure_logging, job_context
from service.pipeline import DEFAULT_METHOD, METHODS, CalibrationRun, run_calibration
from service.publishing import (
    GateMargins,
    Publisher,
    comparable_scores,
    current_decision,
    quality_gate,
)
from service.store import ConflictError, JobRecord, JobStatus, ServiceError, Store, StoreError

logger = logging.getLogger(__name__)
POLL_INTERVAL_S = 1.0  # how often an idle worker looks for jobs queued by other processes
PROGRESS_INTERVAL_S = 0.5  # at most this often a job writes a progress event
SHUTDOWN_GRACE_S = 10.0  # on shutdown a running job gets this long to notice its cancel request
PR_SET_PDEATHSIG = 1  # prctl option: signal this process when its parent dies (Linux)
CRASH_REASON = "interrupted: the worker stopped while this job was running (found at start-up)"


class JobKind(StrEnum):
    CALIBRATE = "calibrate"
    NIGHTLY = "nightly"


class JobCancelledError(ServiceError):
    """Raised inside a job process when the job's cancel request is seen at a check point."""


class UnknownMethodError(ServiceError):
    """Raised when a calibration is requested with a method the pipeline does not have."""


class JobRefusedError(ServiceError):
    """Raised (as data, in the job's error) when a job cannot produce a result, with the reason."""


@dataclass(frozen=True, slots=True)
class WorkerConfig:
    """What jobs need from the settings (picklable)."""

    database: Path
    versions_dir: Path
    sessions_dir: Path
    workers: int = 2
    method: str = DEFAULT_METHOD
    auto_publish: bool = True
    margins: GateMargins = field(default_factory=lambda: GateMargins(1.0, 0.1))
    drift_threshold_mm: float = 5.0
    drift_threshold_deg: float = 0.5
    log_format: str | None = None  # the job process logs like the server (None: leave its logging as it is)


@dataclass(frozen=True, slots=True)
class JobSpec:
    """One claimed job as the job process gets it."""

    job: JobRecord
    config: WorkerConfig
    session_folder: Path | None


@dataclass(frozen=True, slots=True)
class JobOutcome:
    """What a job process returns: a document to publish (JSON, or None) and data about the run."""

    document_json: str | None = None
    report: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)


class JobHandler(Protocol):
    """One kind of job: ``run`` in the job process, ``finish`` in the worker."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome: ...

    def finish(self, job: JobRecord, outcome: JobOutcome, worker: Worker) -> None: ...

    def ended(self, job: JobRecord, status: JobStatus, error: str | None, worker: Worker) -> None:
        """Called when the job ended without ``finish`` (failed or cancelled)."""
        ...


class JobContext:
    """A job's link to the database from inside the job process: stages, progress, cancel checks."""

    def __init__(self, store: Store, job_id: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.store = store
        self.job_id = job_id
        self._clock = clock
        self._last_progress_s = -PROGRESS_INTERVAL_S

    def check_cancel(self) -> None:
        if self.store.cancel_requested(self.job_id):
            raise JobCancelledError(f"job {self.job_id} was cancelled")

    def stage(self, name: str) -> None:
        """Enter stage ``name`` (a cancel check point)."""
        self.check_cancel()
        self.store.set_job_progress(self.job_id, name, 0.0)
        self.store.add_event("job", {"job_id": self.job_id, "status": "running", "stage": name, "progress": 0.0})

    def progress(self, stage: str, done: int, total: int) -> None:
        """Report ``done`` of ``total`` in ``stage`` (throttled) and check for a cancel request."""
        now = self._clock()
        if done == total or now - self._last_progress_s >= PROGRESS_INTERVAL_S:
            self._last_progress_s = now
            fraction = done / total if total else 1.0
            self.store.set_job_progress(self.job_id, stage, fraction)
            self.store.add_event("job", {"job_id": self.job_id, "status": "running", "stage": stage,
                                         "progress": round(fraction, 3), "done": done, "total": total})
        self.check_cancel()

    def progress_factory(self) -> Callable[[str], Callable[[int, int], None]]:
        """The pipeline's ``progress`` argument: each stage start is a check point."""

        def start(stage: str) -> Callable[[int, int], None]:
            self.stage(stage)
            return lambda done, total: self.progress(stage, done, total)

        return start


# --------------------------------------------------------------------------------------------
# The job process


def _die_with_parent(parent_pid: int) -> None:
    """Job-process initializer: get SIGKILL when the worker dies, so no orphan publishes or lingers.

    A worker that stopped while this process was still starting (spawn and imports take seconds)
    never sends the signal: then the process ends here."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the server, which stops the job


def _ready() -> bool:
    return True


def run_in_job_process(handler: JobHandler, spec: JobSpec) -> tuple[str, JobOutcome | str]:
    """Entry point of the job process: ``("ok", outcome)``, ``("cancelled", why)`` or ``("failed", why)``.

    Everything the job logs carries its ``job_id``."""
    if spec.config.log_format is not None:
        configure_logging(spec.config.log_format)
    store = Store(spec.config.database)
    context = JobContext(store, spec.job.id)
    try:
        context.check_cancel()
        with job_context(spec.job.id):
            return "ok", handler.run(spec, context)
    except JobCancelledError as error:
        return "cancelled", str(error)
    except (JobRefusedError, CameraError, CalibrationError, StoreError, OSError) as error:
        return "failed", str(error)
    except Exception as error:
        return "failed", f"unexpected {type(error).__name__}: {error}\n{traceback.format_exc(limit=5)}"
    finally:
        store.close()


# --------------------------------------------------------------------------------------------
# Calibration jobs


def _ground_truth_summary(run: CalibrationRun) -> dict[str, Any] | None:
    root = run.recordings.root
    if not (root / GROUND_TRUTH_FILE).is_file() or not run.result.cameras:
        return None
    truth = load_ground_truth(root)
    errors = ground_truth_errors(run.result.transforms, truth.T_reference_from_camera, run.result.reference_camera)
    return {
        "max_rotation_deg": errors.max_rotation_deg, "mean_rotation_deg": errors.mean_rotation_deg,
        "max_translation_mm": errors.max_translation_mm, "mean_translation_mm": errors.mean_translation_mm,
        "cameras": [{"serial": e.serial, "rotation_deg": e.rotation_deg, "translation_mm": e.translation_mm}
                    for e in errors.cameras],
    }


def calibration_report(run: CalibrationRun, document: ExtrinsicsDocument) -> dict[str, Any]:
    """The JSON report of one calibration: cameras, what was left out and why, metrics, time, and
    the result view's distance histograms and merged cloud (``service.calibration_views``)."""
    result = run.result
    started = time.perf_counter()
    views = calibration_views(run.observations, result, run.depth_intrinsics)
    views_s = time.perf_counter() - started
    return {
        "method": run.method,
        "created_at": document.created_at,
        "source": document.source,
        "cameras": [camera.model_dump(mode="json", exclude={"T_reference_from_camera"})
                    for camera in document.cameras],
        "uncalibrated": [{"serial": c.serial, "row": c.row, "col": c.col, "reason": c.reason}
                         for c in result.uncalibrated],
        "rejected": [{"serial": r.serial, "position": r.position, "reason": r.reason} for r in run.rejected],
        "outliers": [{"serial": o.serial, "position": o.position, "reason": o.reason,
                      "distance_mm": o.distance_mm, "angle_deg": o.angle_deg} for o in result.outliers],
        "metrics": document.metrics,
        "stage_times_s": {**run.stage_times_s, "result_views": views_s},
        "ground_truth": _ground_truth_summary(run),
        **views,
    }


def check_usable(document: ExtrinsicsDocument) -> None:
    """JobRefusedError when no camera besides the reference was calibrated (nothing worth storing)."""
    others = [c for c in document.cameras if c.serial != document.reference_camera]
    if not others:
        reasons = "; ".join(f"{u['serial']}: {u['reason']}" for u in (document.model_extra or {}).get(
            "uncalibrated", [])[:3])
        raise JobRefusedError(f"no camera besides the reference could be calibrated ({reasons})")


class CalibrateHandler:
    """``POST /api/sessions/{id}/calibrate``: calibrate a session's recordings; publish per the gate."""

    def run(self, spec: JobSpec, context: JobContext) -> JobOutcome:
        if spec.session_folder is None:
            raise JobRefusedError(f"job {spec.job.id} names no session")
        context.stage("reading")
        open_recording_set(spec.session_folder)  # a clear error before any work
        run = run_calibration(spec.session_folder, spec.job.method, spec.config.workers,
                              progress=context.progress_factory())
        context.stage("publishing")
        source = {"session": spec.job.session_id, "job": spec.job.id, "positions": len(run.recordings.positions),
                  "recordings": run.recordings.recording_count}
        document = document_from_result(run.result, source, sensors=run.sensors)
        check_usable(document)
        return JobOutcome(document.model_dump_json(), calibration_report(run, document),
                          {"booth": list(run.recordings.booth.serials)})

    def finish(self, job: JobRecord, outcome: JobOutcome, worker: Worker) -> None:
        if outcome.document_json is None:
            raise JobRefusedError("the calibration produced no document")
        document = ExtrinsicsDocument.model_validate_json(outcome.document_json)
        current = worker.publisher.current()
        scores, current_scores = comparable_scores(document, current.document if current else None)
        verdict = quality_gate(document, outcome.details.get("booth", []), worker.config.margins, scores,
                               current_scores)
        make_current, reason = current_decision(current is not None, worker.config.auto_publish, verdict)
        report = {**outcome.report, "job_id": job.id, "session_id": job.session_id,
                  "quality_gate": {"passed": verdict.passed, "reasons": list(verdict.reasons)},
                  "published": make_current, "publish_reason": reason}
        worker.publish_for_job(job, document, verdict, make_current, reason, report, origin="calibrate")

    def ended(self, job: JobRecord, status: JobStatus, error: str | None, worker: Worker) -> None:
        """Nothing beyond the job's own row."""


def enqueue_calibration(store: Store, session_id: int, method: str) -> JobRecord:
    """Queue a calibration of a session; ConflictError when it has no captures yet."""
    session = store.session(session_id)
    if not store.positions(session.id):
        raise ConflictError(f"session {session_id} has no captures yet; capture at least one position")
    if method not in METHODS:
        raise UnknownMethodError(f"unknown calibration method {method!r} (available: {', '.join(METHODS)})")
    job = store.enqueue_job(JobKind.CALIBRATE, session.id, method)
    store.add_event("job", {"job_id": job.id, "status": "queued", "kind": job.kind, "session_id": session.id})
    return job


# --------------------------------------------------------------------------------------------
# The worker


class Worker:
    """Claims queued jobs and runs them one at a time in a job process."""

    def __init__(self, store: Store, publisher: Publisher, config: WorkerConfig,
                 handlers: Mapping[str, JobHandler] | None = None) -> None:
        self.store = store
        self.publisher = publisher
        self.config = config
        self.handlers: dict[str, JobHandler] = dict(handlers or {JobKind.CALIBRATE: CalibrateHandler()})
        self.lease_prefix = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._pool: ProcessPoolExecutor | None = None
        self._wake = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.running_job: int | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def recover(self) -> list[int]:
        """Mark jobs left running by a crash as failed (call once at start-up, before ``run``)."""
        failed = self.store.fail_running_jobs(CRASH_REASON)
        for job_id in failed:
            self.store.add_event("job", {"job_id": job_id, "status": "failed", "error": CRASH_REASON})
        return failed

    def close(self, wait: bool = True) -> None:
        """Shut the job process down (``wait=False``: do not wait for a running job; it dies with us)."""
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None

    def warm_up(self) -> None:
        """Start the job process now (spawn and imports take seconds), so the first job starts at once."""
        self._executor().submit(_ready)

    def wake(self) -> None:
        """Tell a serving worker a job was queued (from any thread of this process)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._wake.set)

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            context = multiprocessing.get_context("spawn")  # never fork a process that may hold librealsense
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=context, initializer=_die_with_parent,
                                             initargs=(os.getpid(),))
        return self._pool

    # -- one job -----------------------------------------------------------------------------

    def claim(self) -> JobRecord | None:
        job = self.store.claim_job(f"{self.lease_prefix}-{uuid.uuid4().hex[:8]}")
        if job is not None:
            self.store.add_event("job", {"job_id": job.id, "status": "running", "kind": job.kind})
            logger.info("job %s (%s, session %s) started", job.id, job.kind, job.session_id,
                        extra={"job_id": job.id, "session_id": job.session_id})
        return job

    def spec(self, job: JobRecord) -> JobSpec:
        session = self.store.session(job.session_id) if job.session_id is not None else None
        folder = self.config.sessions_dir / session.folder if session is not None else None
        return JobSpec(job, self.config, folder)

    def submit(self, job: JobRecord) -> Future[tuple[str, JobOutcome | str]]:
        handler = self.handlers.get(job.kind)
        if handler is None:
            future: Future[tuple[str, JobOutcome | str]] = Future()
            future.set_result(("failed", f"unknown job kind {job.kind!r}"))
            return future
        spec = self.spec(job)
        try:
            return self._executor().submit(run_in_job_process, handler, spec)
        except BrokenProcessPool:  # the job process died since the last job: start a fresh one
            self._pool = None
            return self._executor().submit(run_in_job_process, handler, spec)

    def finish(self, job: JobRecord, result: tuple[str, JobOutcome | str] | BaseException) -> JobRecord:
        """Publish a job's outcome, or record why it failed or was cancelled."""
        if isinstance(result, BrokenProcessPool):
            self._pool = None
            result = ("failed", "the job process crashed")
        elif isinstance(result, BaseException):
            result = ("failed", f"{type(result).__name__}: {result}")
        status, payload = result
        if status == "ok" and self.store.cancel_requested(job.id):
            status, payload = "cancelled", f"job {job.id} was cancelled"
        if status == "ok" and isinstance(payload, JobOutcome):
            try:
                self.handlers[job.kind].finish(job, payload, self)
            except (JobRefusedError, CalibrationError, CameraError, StoreError, OSError, ValueError) as error:
                self._end(job, JobStatus.FAILED, str(error))
            except Exception as error:  # a failed job is data: the worker keeps running
                logger.exception("job %s: publishing its outcome failed", job.id, extra={"job_id": job.id})
                self._end(job, JobStatus.FAILED, f"unexpected {type(error).__name__}: {error}")
        else:
            self._end(job, JobStatus.CANCELLED if status == "cancelled" else JobStatus.FAILED, str(payload))
        return self.store.job(job.id)

    def _end(self, job: JobRecord, status: JobStatus, error: str | None) -> None:
        with self.store.transaction() as connection:
            ended = self.store.finish_job(job.id, job.lease, status, error, None, None, connection)
            if ended:
                self.store.add_event("job", {"job_id": job.id, "status": status, "error": error},
                                     connection=connection)
        if ended:
            log = logger.info if status is JobStatus.CANCELLED else logger.warning
            log("job %s %s: %s", job.id, status, error, extra={"job_id": job.id, "session_id": job.session_id})
        handler = self.handlers.get(job.kind)
        if ended and handler is not None:
            handler.ended(job, status, error, self)

    def publish_for_job(self, job: JobRecord, document: ExtrinsicsDocument, verdict: Any, make_current: bool,
                        reason: str, report: dict[str, Any], origin: str,
                        outcome: dict[str, Any] | None = None) -> int:
        """Store the job's version and finish the job in one transaction (vetoed if the lease was lost)."""

        def finish_job(connection: Any, version: int) -> None:
            done = {"published": make_current, "reason": reason, "gate": list(verdict.reasons), **(outcome or {})}
            if not self.store.finish_job(job.id, job.lease, JobStatus.SUCCEEDED, None, version, done, connection):
                raise StoreError(f"job {job.id} lost its lease (recovered by another worker); not published")
            self.store.add_event("job", {"job_id": job.id, "status": "succeeded", "version": version,
                                         "published": make_current}, connection=connection)

        record = self.publisher.publish(
            document, origin=origin, verdict=verdict, make_current=make_current, reason=reason, report=report,
            job_id=job.id, session_id=job.session_id, on_commit=finish_job,
        )
        logger.info("job %s succeeded: version %s %s (%s)", job.id, record.version,
                    "is current" if make_current else "was kept aside", reason,
                    extra={"job_id": job.id, "session_id": job.session_id, "version": record.version})
        return record.version

    def finish_without_version(self, job: JobRecord, outcome: dict[str, Any]) -> None:
        """Succeed a job that rightly published nothing (e.g. a night without drift)."""
        with self.store.transaction() as connection:
            if self.store.finish_job(job.id, job.lease, JobStatus.SUCCEEDED, None, None, outcome, connection):
                self.store.add_event("job", {"job_id": job.id, "status": "succeeded", "version": None},
                                     connection=connection)
                logger.info("job %s succeeded without a new version", job.id, extra={"job_id": job.id})

    # -- modes -------------------------------------------------------------------------------

    def run_one(self) -> JobRecord | None:
        """Claim and run one job to its end (blocking); None when the queue is empty."""
        job = self.claim()
        if job is None:
            return None
        self.running_job = job.id
        try:
            try:
                result: tuple[str, JobOutcome | str] | BaseException = self.submit(job).result()
            except Exception as error:
                result = error
            return self.finish(job, result)
        finally:
            self.running_job = None

    def run_burst(self) -> list[JobRecord]:
        """Run jobs until the queue is empty; returns them as they ended."""
        finished = []
        while (job := self.run_one()) is not None:
            finished.append(job)
        return finished

    async def run(self, stop: asyncio.Event) -> None:
        """Serve forever (until ``stop``): the event loop only waits; jobs run in the job process."""
        self._wake = asyncio.Event()
        loop = self._loop = asyncio.get_running_loop()
        while not stop.is_set():
            try:
                job = await asyncio.to_thread(self.claim)
                if job is None:
                    await self._idle(stop)
                    continue
                await self._serve_one(job, loop)
            except (StoreError, sqlite3.Error, OSError):  # e.g. the disk or database briefly unavailable
                logger.exception("the worker could not take or finish a job; trying again")
                await self._idle(stop)

    async def _serve_one(self, job: JobRecord, loop: asyncio.AbstractEventLoop) -> None:
        self.running_job = job.id
        try:
            future = asyncio.wrap_future(self.submit(job), loop=loop)
            result: tuple[str, JobOutcome | str] | BaseException
            try:
                result = await future
            except Exception as error:
                result = error
            await asyncio.to_thread(self.finish, job, result)
        finally:
            self.running_job = None

    async def _idle(self, stop: asyncio.Event) -> None:
        self._wake.clear()
        waiters = [asyncio.ensure_future(self._wake.wait()), asyncio.ensure_future(stop.wait())]
        _done, pending = await asyncio.wait(waiters, timeout=POLL_INTERVAL_S, return_when=asyncio.FIRST_COMPLETED)
        for waiter in pending:
            waiter.cancel()

    async def stop_running_job(self) -> None:
        """On shutdown: ask the running job to stop; it is failed at the next start-up if it does not."""
        if self.running_job is not None:
            with contextlib.suppress(StoreError):
                await asyncio.to_thread(self.store.request_cancel, self.running_job)

"""The capture desk: sessions and captures (one at a time, durable files, rows, events,
idempotency), each capture's cube check after its answer, and camera previews (each camera's
latest frame: a live camera's newest streamed one, which a capture never waits for)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import sqlite3
import threading
import uuid
from collections.abc import Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from calibration.features import FeatureParams
from cameras.capture import (
    CameraSummary,
    CaptureManager,
    CaptureStorageError,
    FaceCheck,
    PositionCapture,
    SummaryLevel,
    discard_position,
    ensure_session,
    free_bytes,
    recover_session,
)
from cameras.errors import CameraError, CaptureError, HeightUnavailableError
from cameras.interface import CameraBackend
from cameras.isolation import IsolatedPool
from cameras.recording_set import GROUND_TRUTH_FILE
from service.errors import CaptureBusyError, CaptureFailedError, IdempotencyMismatchError, NoFrameError
from service.exports import write_text_atomically
from service.previews import Preview, PreviewChecks
from service.simulated_booth import simulated_ground_truth
from service.store import IdempotentRequest, NotFoundError, PositionRecord, SessionRecord, Store

logger = logging.getLogger(__name__)
INTERRUPTED_CAPTURE = "interrupted: the service stopped during this capture (found at start-up)"
LOST_CHECK = "not checked: the service stopped before this camera's cube check (the calibration checks it)"
EVENT_BATCH = 500  # events read per query when start-up looks for captures without an end


def summary_dict(summary: CameraSummary, session_folder: Path, checking: bool = False) -> dict[str, Any]:
    """A camera's capture summary as the API reports it (file relative to the session); ``checking``:
    its cube check is still to come."""
    return {
        "serial": summary.serial,
        "ok": summary.error is None and summary.path is not None,
        "file": str(summary.path.relative_to(session_folder)) if summary.path is not None else None,
        "frames_kept": summary.frames_kept,
        "depth_fill_rate": summary.depth_fill_rate,
        "cube_seen": summary.cube_seen,
        "three_faces": summary.three_faces,
        "note": summary.note,
        "error": summary.error,
        "checking": checking,
    }


def grouped_errors(cameras: list[dict[str, Any]]) -> str:
    """The cameras' errors, each reason once with the serials it names (a lost host fails them all alike)."""
    serials_by_reason: dict[str, list[str]] = {}
    for camera in cameras:
        if camera["error"]:
            reason = camera["error"].removeprefix(f"camera {camera['serial']}: ")
            serials_by_reason.setdefault(reason, []).append(camera["serial"])
    return "; ".join(f"{', '.join(serials)}: {reason}" for reason, serials in serials_by_reason.items())


def checked_summary(camera: Mapping[str, Any], summary: CameraSummary | None) -> dict[str, Any]:
    """A camera's recorded summary with its cube check's outcome (one that was not checked: unchanged)."""
    if summary is None:
        return dict(camera)
    return {**camera, "cube_seen": summary.cube_seen, "three_faces": summary.three_faces, "note": summary.note,
            "checking": False}


def _request_hash(body: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode("utf-8")).hexdigest()


class CameraGate:
    """One capture at a time: a second one is refused (CaptureBusyError naming the running one).
    Previews never take the cameras: they read each camera's latest frame."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._capture = ""  # what is capturing, "" when nothing

    @contextlib.contextmanager
    def capture(self, what: str) -> Iterator[None]:
        with self._lock:
            if self._capture:
                raise CaptureBusyError(f"{self._capture} is running; try again when it has finished")
            self._capture = what
        try:
            yield
        finally:
            with self._lock:
                self._capture = ""


class CaptureDesk:
    """Sessions and captures: one capture at a time, durable files, rows, events, idempotency.

    Every capture that starts emits a ``capture`` event ``running`` and exactly one end event with
    the same ``capture_id``: ``done`` (recorded in the same transaction as the position) or
    ``failed`` with the error; one a crash cut off is ended by :meth:`recover` at start-up.
    A capture answers once its files and rows are durable; its cube check (the calibration's feature
    extraction on every camera, kept for the calibration) runs after, one capture at a time, and ends
    in a ``capture_check`` event with the cameras' results, which the position's rows then hold
    (until then each camera says ``checking``). The next capture waits for it.
    ``min_free_bytes`` is the free space a capture must leave on the data folder's disk;
    ``extractor`` the worker processes of the cube checks.
    """

    def __init__(self, store: Store, backend: CameraBackend, sessions_dir: Path, feature_params: FeatureParams,
                 min_free_bytes: int = 0, extractor: IsolatedPool | None = None) -> None:
        self.store = store
        self.backend = backend
        self.sessions_dir = Path(sessions_dir)
        self.feature_params = feature_params
        self.min_free_bytes = min_free_bytes
        self.extractor = extractor
        self._gate = CameraGate()
        self._checks = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cube-check")
        self._check: Future[None] | None = None
        # each camera's newest cube check, in memory only (a check segments and fits the cube)
        self._previews = PreviewChecks(feature_params, backend.booth.cube_edge_m)

    def create_session(self, kind: str = "full", name: str = "") -> SessionRecord:
        session = self.store.create_session(kind, name)
        ensure_session(self.sessions_dir / session.folder, self.backend.booth)
        truth = simulated_ground_truth(self.backend)
        if truth is not None:  # a simulated booth knows the answer: reports measure against it
            write_text_atomically(self.sessions_dir / session.folder / GROUND_TRUTH_FILE, json.dumps(truth, indent=1))
        self.store.add_event("session", {"session_id": session.id, "kind": kind})
        return session

    def capture(self, session_id: int, height: int, request: IdempotentRequest | None = None) -> dict[str, Any]:
        """Capture height ``height`` on every camera into the session; the per-camera summary.
        ``request``: the Idempotency-Key request it answers, recorded with the position."""
        session = self.store.session(session_id)
        folder = self.sessions_dir / session.folder
        with self._gate.capture(f"a capture of height {height} for session {session_id}"), self._previews.held():
            self.finish_check()  # the last capture's check still writes into the session folder
            capture_id = uuid.uuid4().hex
            try:
                self.store.add_event("capture", {"session_id": session_id, "height": height, "status": "running",
                                                 "capture_id": capture_id})
            except sqlite3.Error as error:
                if error.sqlite_errorcode == sqlite3.SQLITE_FULL:
                    raise self._database_full(height, error, "nothing was captured") from error
                raise
            try:
                return self._record(session_id, folder, height, capture_id, request)
            except Exception as error:
                logger.warning("capture of height %s for session %s failed: %s", height, session_id, error,
                               extra={"session_id": session_id, "capture_id": capture_id})
                with contextlib.suppress(sqlite3.Error):  # a full database: start-up recovery ends it instead
                    self.store.add_event("capture", {"session_id": session_id, "height": height, "status": "failed",
                                                     "capture_id": capture_id, "error": str(error)})
                raise

    def _record(self, session_id: int, folder: Path, height: int, capture_id: str,
                request: IdempotentRequest | None) -> dict[str, Any]:
        result = self._capture(folder, height)
        later = set(result.faces_later.bursts) if result.faces_later is not None else set()
        cameras = [summary_dict(summary, folder, summary.serial in later) for summary in result.cameras]
        if not result.written:
            raise CaptureFailedError(f"capture of height {height}: no camera delivered frames "
                                     f"({grouped_errors(cameras)})")
        done = {"session_id": session_id, "position": result.position, "height": height, "status": "done",
                "capture_id": capture_id, "written": len(result.written), "failed": list(result.failed)}
        body = {"position": result.position, "height": height, "source": result.source,
                "elapsed_s": result.elapsed_s, "cameras": cameras}
        try:
            self.store.add_position(session_id, result.position, height, int(result.position.rsplit("-c", 1)[1]),
                                    cameras, event=done, response=(request, body) if request is not None else None)
        except Exception as error:
            discard_position(folder / result.position)  # files the store does not know are no capture
            if isinstance(error, sqlite3.Error) and error.sqlite_errorcode == sqlite3.SQLITE_FULL:
                raise self._database_full(height, error, "the capture's files were removed") from error
            raise
        where = {"session_id": session_id, "position": result.position, "capture_id": capture_id}
        for camera in cameras:
            if camera["error"]:
                logger.warning("camera %s missed %s: %s", camera["serial"], result.position, camera["error"],
                               extra={**where, "serial": camera["serial"]})
        logger.info("captured %s for session %s: %d cameras written, %d failed, %.1f s", result.position, session_id,
                    len(result.written), len(result.failed), result.elapsed_s, extra=where)
        if result.faces_later is not None:
            self._check = self._checks.submit(self._check_faces, session_id, result.position, capture_id, cameras,
                                              result.faces_later)
        return body

    def finish_check(self) -> None:
        """Wait until the last capture's cube check has ended (its results recorded, or its failure logged)."""
        if self._check is not None:
            self._check.result()

    def _check_faces(self, session_id: int, position: str, capture_id: str, cameras: list[dict[str, Any]],
                     check: FaceCheck) -> None:
        """A capture's cube check: its cameras' results into the position's rows and a ``capture_check`` event."""
        where = {"session_id": session_id, "position": position, "capture_id": capture_id}
        try:
            found = check.run(self.extractor)
            checked = [checked_summary(camera, found.get(camera["serial"])) for camera in cameras]
            self.store.update_captures(session_id, position, checked,
                                       event={**where, "cameras": checked})
        except Exception as error:  # the check only advises: the capture stays recorded, the calibration extracts
            logger.warning("the cube check of %s for session %s failed: %s", position, session_id, error, extra=where)
            return
        seen = sum(bool(camera["three_faces"]) for camera in checked)
        logger.info("checked %s for session %s: %d of %d cameras saw the cube's 3 faces", position, session_id,
                    seen, len(checked), extra=where)

    def _database_full(self, height: int, error: sqlite3.Error, outcome: str) -> CaptureStorageError:
        return CaptureStorageError(f"capture of height {height}: the database {self.store.path} is full ({error}); "
                                   f"{outcome}", self.store.path.parent, free_bytes(self.store.path.parent))

    def _capture(self, folder: Path, height: int) -> PositionCapture:
        manager = CaptureManager(self.backend, folder, summary=SummaryLevel.FACES, feature_params=self.feature_params,
                                 min_free_bytes=self.min_free_bytes, faces_later=True)
        try:
            return manager.capture(height)
        except CaptureError as error:
            if isinstance(error.result, PositionCapture):
                return error.result  # some cameras failed: the summary says which and why
            raise CaptureFailedError(str(error)) from error
        except (CaptureStorageError, HeightUnavailableError):
            raise
        except CameraError as error:
            raise CaptureFailedError(str(error)) from error

    def recover(self) -> list[Path]:
        """Start-up: sweep what interrupted captures left in every session, discard position folders
        the store never recorded, and end every capture a crash left without an end event.
        Returns the paths removed."""
        removed = []
        for session in self.store.sessions():
            positions = self.store.positions(session.id)
            removed += recover_session(self.sessions_dir / session.folder, [position.name for position in positions])
            for position in positions:
                if any(camera.get("checking") for camera in position.cameras):
                    self._end_lost_check(session.id, position)
        started: dict[str, dict[str, Any]] = {}
        ended: set[str] = set()
        after = 0
        while events := self.store.events_after(after, EVENT_BATCH):
            for event in events:
                capture_id = event.data.get("capture_id") if event.kind == "capture" else None
                if capture_id is None:
                    continue
                if event.data.get("status") == "running":
                    started[capture_id] = event.data
                else:
                    ended.add(capture_id)
            after = events[-1].id
        for capture_id, data in started.items():
            if capture_id not in ended:
                self.store.add_event("capture", {"session_id": data.get("session_id"), "height": data.get("height"),
                                                 "status": "failed", "capture_id": capture_id,
                                                 "error": INTERRUPTED_CAPTURE})
        return removed

    def _end_lost_check(self, session_id: int, position: PositionRecord) -> None:
        """A cube check the service stopped before: the cameras say so (the calibration extracts them)."""
        cameras = [{**camera, "checking": False, "note": LOST_CHECK} if camera.get("checking") else dict(camera)
                   for camera in position.cameras]
        self.store.update_captures(session_id, position.name, cameras,
                                   event={"session_id": session_id, "position": position.name, "cameras": cameras})

    def capture_once(self, session_id: int, height: int, key: str | None) -> dict[str, Any]:
        """``capture`` honouring an Idempotency-Key: a repeat returns the first response."""
        if not key:
            return self.capture(session_id, height)
        request = IdempotentRequest(f"capture:{session_id}", key, _request_hash({"height": height}))
        saved = self.store.idempotent_response(request.scope, key)
        if saved is not None:
            if saved.request_hash != request.request_hash:
                raise IdempotencyMismatchError(f"Idempotency-Key {key!r} was used for a different request")
            return saved.body
        return self.capture(session_id, height, request)

    def preview(self, serial: str) -> Preview:
        """The camera's preview: its latest frame (a live camera's newest streamed one, a simulated
        booth's last captured one), with the newest cube check drawn (a simulated frame's own)."""
        if serial not in self.backend.booth.serials:
            raise NotFoundError(f"camera {serial} is not in this booth")
        frame = self.backend.latest_frame(serial)
        if frame is None:
            waiting = ("it has not streamed a settled frame yet" if self.backend.name == "live"
                       else f"capture a position first ({self.backend.name} booth: previews show the last capture)")
            raise NoFrameError(f"camera {serial} has no frame yet: {waiting}")
        return self._previews.preview(frame, wait=self.backend.name != "live")

    def close(self) -> None:
        """Finish the running capture's cube check; stop the background cube checks of previews."""
        self._checks.shutdown(wait=True)
        self._previews.close()

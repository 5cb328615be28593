"""The FastAPI application: ``create_app(settings)`` composes the service; nothing is built at import.

``ServiceContext`` is the composition root (store, publisher, worker, capture desk, camera
backend); ``create_app`` wires it into routes (one router per resource, ``service/routes``), the
error table (every domain error to one HTTP status, as problem+json), the body limit and the
Host/Origin checks, and runs the worker and the nightly scheduler beside the server.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import hashlib
import json
import logging
import sqlite3
import threading
import uuid
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from calibration.camera_model import deproject, project
from calibration.errors import CalibrationError
from calibration.features import FeatureParams, observe_cube_with_diagnostics
from calibration.observation import CubeObservation
from calibration.rgbd import RGBDFrame
from calibration.transforms import apply_transform
from cameras.booth_config import load_booth_config
from cameras.capture import (
    CameraSummary,
    CaptureManager,
    CaptureStorageError,
    PositionCapture,
    SummaryLevel,
    discard_position,
    ensure_session,
    free_bytes,
    partial_view_note,
    recover_session,
)
from cameras.errors import CameraError, CaptureError
from cameras.interface import Burst, CameraBackend, CameraHealth, CameraResult, register_backend
from cameras.isolation import IsolatedPool
from cameras.playback_backend import captures_by_height
from cameras.recording import DeviceInfo
from cameras.recording_set import GROUND_TRUTH_FILE, open_recording_set
from service.auth import (
    AuthenticationError,
    BadHostError,
    CrossOriginError,
    PermissionDeniedError,
    token_hash,
)
from service.exports import write_text_atomically
from service.nightly import CronSchedule, NightlyHandler, NightlyScheduler, parse_cron, start_night
from service.pipeline import DEFAULT_METHOD, booth_feature_params
from service.publishing import GateMargins, Publisher, PublishError
from service.settings import Settings, SettingsError
from service.store import (
    ConflictError,
    IdempotentRequest,
    NotFoundError,
    ServiceError,
    SessionRecord,
    Store,
    StoreError,
    open_store,
)
from service.worker import SHUTDOWN_GRACE_S, CalibrateHandler, JobKind, UnknownMethodError, Worker, WorkerConfig

PROBLEM_JSON = "application/problem+json"
JPEG_QUALITY = 85
MASK_COLOUR_RGB = (255, 0, 255)  # magenta: never the cube's green
MASK_ALPHA = 0.45  # how strongly the mask tints the colour image
MASK_SPLAT_PX = 5  # depth-pixel mask points are dilated this much in the colour image
LIVE_PREVIEW_HEIGHT = 0  # the live booth ignores the height of a capture
PREVIEW_FRAMES = 1
PREVIEW_WAIT_S = 2.0  # a live preview waits this long for another camera's preview before showing the last frame
PREVIEW_RETRY_AFTER_S = 1  # Retry-After of a preview refused while the cameras are busy
PREVIEW_DRAIN_S = 30.0  # a capture waits this long for the live preview in flight (bounded by its own timeouts)
INTERRUPTED_CAPTURE = "interrupted: the service stopped during this capture (found at start-up)"
EVENT_BATCH = 500  # events read per query when start-up looks for captures without an end
EXTRINSICS_PATH = "/api/extrinsics"
WEB_DIR = Path(__file__).resolve().parents[1] / "web"  # the operator page, served at / when present


class CaptureBusyError(ConflictError):
    """Raised when a capture is requested while another capture is running; names it."""


class CaptureFailedError(ServiceError):
    """Raised when a capture could not start or no camera delivered frames; says why, per camera."""


class IdempotencyMismatchError(ServiceError):
    """Raised when an Idempotency-Key is reused with a different request body."""


class NoFrameError(NotFoundError):
    """Raised when a preview is asked of a simulated camera that has not been captured yet."""


class PreviewBusyError(ServiceError):
    """Raised when a live preview cannot use the cameras now (a capture, or another camera's preview,
    is running) and the camera has no earlier frame to show; ``retry_after_s`` says when to ask again."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


# Every domain error and the HTTP status it becomes: the one table.
ERROR_STATUS: dict[type[Exception], int] = {
    AuthenticationError: 401,
    PermissionDeniedError: 403,
    CrossOriginError: 403,
    BadHostError: 400,
    NotFoundError: 404,
    ConflictError: 409,
    CaptureBusyError: 409,
    IdempotencyMismatchError: 422,
    UnknownMethodError: 422,
    CaptureFailedError: 503,
    PreviewBusyError: 503,
    CameraError: 503,
    CaptureStorageError: 507,
    PublishError: 500,
    StoreError: 500,
}


# --------------------------------------------------------------------------------------------
# Previews


class PreviewTap:
    """A CameraBackend that keeps each camera's latest frame in memory (never on disk) for previews."""

    def __init__(self, backend: CameraBackend) -> None:
        self._backend = register_backend(backend)
        self.inner = self._backend
        self._latest: dict[str, RGBDFrame] = {}
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return self._backend.name

    @property
    def booth(self) -> Any:
        return self._backend.booth

    def list_devices(self) -> tuple[DeviceInfo, ...]:
        return self._backend.list_devices()

    def open(self, profile: Any = None) -> None:
        self._backend.open(profile)

    def health(self) -> dict[str, CameraHealth]:
        return self._backend.health()

    def close(self) -> None:
        self._backend.close()

    def capture(self, height: int, frames: int, serials: Sequence[str] | None = None) -> Burst:
        burst = self._backend.capture(height, frames, serials)
        return Burst(burst.source, self._tap(burst.results))

    def _tap(self, results: Iterator[CameraResult]) -> Iterator[CameraResult]:
        for result in results:
            if result.recording is not None:
                frames = result.recording.frames()
                if frames:
                    with self._lock:
                        self._latest[result.serial] = frames[len(frames) // 2]
            yield result

    def latest(self, serial: str) -> RGBDFrame | None:
        with self._lock:
            return self._latest.get(serial)


@dataclass(frozen=True, slots=True)
class Preview:
    """A camera's colour image with the cube mask drawn (JPEG bytes) and what the check found."""

    jpeg: bytes
    cube_seen: bool
    three_faces: bool
    note: str


def _mask_in_colour(frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
    """The depth-image cube mask mapped into the colour image (uint8, 0/255)."""
    assert frame.color_rgb is not None and frame.color_intrinsics is not None
    height, width = frame.color_rgb.shape[:2]
    out = np.zeros((height, width), dtype=np.uint8)
    rows, cols = np.nonzero(mask)
    depth = frame.depth_m[rows, cols]
    keep = depth > 0
    if not np.any(keep):
        return out
    points = deproject(frame.depth_intrinsics, np.column_stack([cols, rows])[keep], depth[keep])
    pixels = project(frame.color_intrinsics, apply_transform(frame.color_from_depth, points))
    pixels = pixels[np.all(np.isfinite(pixels), axis=1)].round().astype(int)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    out[pixels[inside, 1], pixels[inside, 0]] = 255
    return cv2.dilate(out, np.ones((MASK_SPLAT_PX, MASK_SPLAT_PX), np.uint8))


def render_preview(frame: RGBDFrame, params: FeatureParams, edge_m: float) -> Preview:
    """Segment and fit the cube on one frame; draw the mask over the colour image as JPEG."""
    if frame.color_rgb is None or frame.color_intrinsics is None:
        raise CaptureFailedError(f"camera {frame.serial}: the recording has no colour stream")
    try:
        diagnostics = observe_cube_with_diagnostics([frame], "preview", edge_m=edge_m, params=params)
    except CalibrationError as error:
        diagnostics, note = None, str(error)
    image = frame.color_rgb.copy()
    mask = diagnostics.mask if diagnostics is not None else None
    seen = mask is not None and mask.found
    if seen and mask is not None:
        region = _mask_in_colour(frame, mask.mask) > 0
        tint = np.array(MASK_COLOUR_RGB, dtype=np.float64)
        image[region] = (image[region] * (1 - MASK_ALPHA) + tint * MASK_ALPHA).astype(np.uint8)
        contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, MASK_COLOUR_RGB, 2)
    result = diagnostics.result if diagnostics is not None else None
    three = isinstance(result, CubeObservation) and result.complete
    if isinstance(result, CubeObservation):
        note = "" if three else partial_view_note(result)
    elif result is not None:
        note = result.reason
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise CaptureFailedError(f"camera {frame.serial}: the preview could not be encoded")
    return Preview(encoded.tobytes(), seen, three, note)


# --------------------------------------------------------------------------------------------
# Captures


def summary_dict(summary: CameraSummary, session_folder: Path) -> dict[str, Any]:
    """A camera's capture summary as the API reports it (file relative to the session)."""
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
    }


def simulated_ground_truth(backend: CameraBackend) -> dict[str, Any] | None:
    """The exact camera poses a simulated booth knows (virtual booth, or a virtual-booth recording set)."""
    truth = getattr(backend, "ground_truth", None)
    if callable(truth):
        return truth()
    root = getattr(backend, "root", None)
    if isinstance(root, Path) and (root / GROUND_TRUTH_FILE).is_file():
        return json.loads((root / GROUND_TRUTH_FILE).read_text(encoding="utf-8"))
    return None


def booth_heights(backend: CameraBackend) -> list[int]:
    """The cube heights a simulated booth can serve (1 = h01); empty for the live booth (any height)."""
    virtual = getattr(backend, "virtual_booth", None)
    if virtual is not None:
        return sorted({position.height_index for position in virtual.positions})
    root = getattr(backend, "root", None)
    if isinstance(root, Path):
        return sorted(captures_by_height(list(open_recording_set(root).positions)))
    return []


def _request_hash(body: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode("utf-8")).hexdigest()


class CameraGate:
    """Who may use the cameras: one capture at a time, live previews one at a time, captures first.

    A second capture is refused (CaptureBusyError naming the running one); a capture never is for a
    preview: it waits for the one preview in flight to end, and no preview starts while it runs or
    waits. A preview that cannot have the cameras within its wait gets ``False`` (show the last frame).
    """

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._capture = ""  # what is capturing (or waiting to), "" when nothing
        self._preview = ""  # the camera being previewed, "" when none

    @property
    def capturing(self) -> str:
        with self._condition:
            return self._capture

    @contextlib.contextmanager
    def capture(self, what: str) -> Iterator[None]:
        with self._condition:
            if self._capture:
                raise CaptureBusyError(f"{self._capture} is running; try again when it has finished")
            self._capture = what
            if not self._condition.wait_for(lambda: not self._preview, timeout=PREVIEW_DRAIN_S):
                self._capture = ""
                self._condition.notify_all()
                raise CaptureFailedError(f"{what}: the live preview of camera {self._preview} did not end within "
                                         f"{PREVIEW_DRAIN_S:g} s; the camera process may be hung")
        try:
            yield
        finally:
            with self._condition:
                self._capture = ""
                self._condition.notify_all()

    @contextlib.contextmanager
    def preview(self, serial: str) -> Iterator[bool]:
        with self._condition:
            free = self._condition.wait_for(lambda: self._capture or not self._preview, timeout=PREVIEW_WAIT_S)
            granted = bool(free) and not self._capture
            if granted:
                self._preview = serial
        try:
            yield granted
        finally:
            if granted:
                with self._condition:
                    self._preview = ""
                    self._condition.notify_all()


class CaptureDesk:
    """Sessions and captures: one capture at a time, durable files, rows, events, idempotency.

    Every capture that starts emits a ``capture`` event ``running`` and exactly one end event with
    the same ``capture_id``: ``done`` (recorded in the same transaction as the position) or
    ``failed`` with the error; one a crash cut off is ended by :meth:`recover` at start-up.
    ``min_free_bytes`` is the free space a capture must leave on the data folder's disk;
    ``extractor`` the worker processes that extract each capture's cube (kept for the calibration).
    """

    def __init__(self, store: Store, backend: PreviewTap, sessions_dir: Path, feature_params: FeatureParams,
                 min_free_bytes: int = 0, extractor: IsolatedPool | None = None) -> None:
        self.store = store
        self.backend = backend
        self.sessions_dir = Path(sessions_dir)
        self.feature_params = feature_params
        self.min_free_bytes = min_free_bytes
        self.extractor = extractor
        self._gate = CameraGate()
        # the rendered preview of each camera's latest frame, in memory only: segmenting and fitting
        # the cube again for every refresh of an unchanged frame is what slowed the page's first load
        self._previews: dict[str, tuple[RGBDFrame, Preview]] = {}
        self._previews_lock = threading.Lock()

    def create_session(self, kind: str = "full", name: str = "") -> SessionRecord:
        session = self.store.create_session(kind, name)
        ensure_session(self.sessions_dir / session.folder, self.backend.booth)
        truth = simulated_ground_truth(self.backend.inner)
        if truth is not None:  # a simulated booth knows the answer: reports measure against it
            write_text_atomically(self.sessions_dir / session.folder / GROUND_TRUTH_FILE, json.dumps(truth, indent=1))
        self.store.add_event("session", {"session_id": session.id, "kind": kind})
        return session

    def capture(self, session_id: int, height: int, request: IdempotentRequest | None = None) -> dict[str, Any]:
        """Capture height ``height`` on every camera into the session; the per-camera summary.
        ``request``: the Idempotency-Key request it answers, recorded with the position."""
        session = self.store.session(session_id)
        folder = self.sessions_dir / session.folder
        with self._gate.capture(f"a capture of height {height} for session {session_id}"):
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
                with contextlib.suppress(sqlite3.Error):  # a full database: start-up recovery ends it instead
                    self.store.add_event("capture", {"session_id": session_id, "height": height, "status": "failed",
                                                     "capture_id": capture_id, "error": str(error)})
                raise

    def _record(self, session_id: int, folder: Path, height: int, capture_id: str,
                request: IdempotentRequest | None) -> dict[str, Any]:
        result = self._capture(folder, height)
        cameras = [summary_dict(summary, folder) for summary in result.cameras]
        if not result.written:
            errors = "; ".join(f"{c['serial']}: {c['error']}" for c in cameras if c["error"])
            raise CaptureFailedError(f"capture of height {height}: no camera delivered frames ({errors})")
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
        return body

    def _database_full(self, height: int, error: sqlite3.Error, outcome: str) -> CaptureStorageError:
        return CaptureStorageError(f"capture of height {height}: the database {self.store.path} is full ({error}); "
                                   f"{outcome}", self.store.path.parent, free_bytes(self.store.path.parent))

    def _capture(self, folder: Path, height: int) -> PositionCapture:
        manager = CaptureManager(self.backend, folder, summary=SummaryLevel.FACES, feature_params=self.feature_params,
                                 min_free_bytes=self.min_free_bytes, extractor=self.extractor)
        try:
            return manager.capture(height)
        except CaptureError as error:
            if isinstance(error.result, PositionCapture):
                return error.result  # some cameras failed: the summary says which and why
            raise CaptureFailedError(str(error)) from error
        except CaptureStorageError:
            raise
        except CameraError as error:
            raise CaptureFailedError(str(error)) from error

    def recover(self) -> list[Path]:
        """Start-up: sweep what interrupted captures left in every session, discard position folders
        the store never recorded, and end every capture a crash left without an end event.
        Returns the paths removed."""
        removed = []
        for session in self.store.sessions():
            recorded = [position.name for position in self.store.positions(session.id)]
            removed += recover_session(self.sessions_dir / session.folder, recorded)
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
        """The camera's preview: a fresh frame on the live booth (the last one while the cameras are
        busy capturing), the last captured one otherwise."""
        booth = self.backend.booth
        if serial not in booth.serials:
            raise NotFoundError(f"camera {serial} is not in this booth")
        frame = self._live_frame(serial) if self.backend.name == "live" else self.backend.latest(serial)
        if frame is None:
            raise NoFrameError(f"camera {serial} has no frame yet: capture a position first ({self.backend.name} "
                               "booth: previews show the last capture)")
        with self._previews_lock:
            cached = self._previews.get(serial)
        if cached is not None and cached[0] is frame:
            return cached[1]
        preview = render_preview(frame, self.feature_params, booth.cube_edge_m)
        with self._previews_lock:
            self._previews[serial] = (frame, preview)
        return preview

    def _live_frame(self, serial: str) -> RGBDFrame | None:
        """A fresh frame of ``serial``, or, while a capture or another preview holds the cameras, its
        last frame; PreviewBusyError when it has none yet."""
        with self._gate.preview(serial) as granted:
            if granted:
                for result in self.backend.capture(LIVE_PREVIEW_HEIGHT, PREVIEW_FRAMES, [serial]).results:
                    if result.error is not None:
                        raise CaptureFailedError(str(result.error))
                return self.backend.latest(serial)
        last = self.backend.latest(serial)
        if last is None:
            busy = self._gate.capturing or "another camera's preview"
            raise PreviewBusyError(f"camera {serial}: {busy} is using the cameras and this camera has no earlier "
                                   f"frame; try again in {PREVIEW_RETRY_AFTER_S} s", PREVIEW_RETRY_AFTER_S)
        return last


# --------------------------------------------------------------------------------------------
# Composition


@dataclass(eq=False)
class ServiceContext:
    """Everything a request, the worker or the scheduler uses."""

    settings: Settings
    store: Store
    publisher: Publisher
    worker: Worker
    desk: CaptureDesk
    backend: PreviewTap
    schedule: CronSchedule | None
    settings_token_hash: str | None = None
    tasks: list[asyncio.Task[None]] = field(default_factory=list)

    def close(self) -> None:
        self.worker.close(wait=False)
        self.backend.close()
        if self.desk.extractor is not None:
            self.desk.extractor.shutdown()
        self.store.close()


def open_backend(settings: Settings) -> CameraBackend:
    """The booth the settings name: a playback recording set, else the live cameras of booth.toml."""
    if settings.playback_dir is not None:
        from cameras.playback_backend import PlaybackBackend  # noqa: PLC0415 - only the chosen backend loads

        return PlaybackBackend(settings.playback_dir, workers=settings.workers)
    from cameras.live import LiveBackend  # noqa: PLC0415

    return LiveBackend(load_booth_config(settings.booth_file))


def worker_config(settings: Settings) -> WorkerConfig:
    return WorkerConfig(
        database=settings.database_path, versions_dir=settings.versions_dir, sessions_dir=settings.sessions_dir,
        workers=settings.workers,
        method=settings.method or DEFAULT_METHOD, auto_publish=settings.auto_publish,
        margins=GateMargins(settings.gate_margin_mm, settings.gate_margin_deg),
        drift_threshold_mm=settings.drift_threshold_mm, drift_threshold_deg=settings.drift_threshold_deg,
    )


def build_context(settings: Settings, backend: CameraBackend | None = None) -> ServiceContext:
    """Open the store and the booth and compose the service (no server, nothing started)."""
    store = open_store(settings.database_path)
    publisher = Publisher(store, settings.versions_dir)
    worker = Worker(store, publisher, worker_config(settings),
                    {JobKind.CALIBRATE: CalibrateHandler(), JobKind.NIGHTLY: NightlyHandler()})
    tap = PreviewTap(backend if backend is not None else open_backend(settings))
    params = booth_feature_params(tap.booth)
    desk = CaptureDesk(store, tap, settings.sessions_dir, params, settings.min_free_bytes,
                       IsolatedPool(settings.workers))
    schedule = parse_cron(settings.nightly_cron) if settings.nightly_cron else None
    secret = settings.admin_token.get_secret_value().strip() if settings.admin_token else ""
    return ServiceContext(settings, store, publisher, worker, desk, tap, schedule,
                          token_hash(secret) if secret else None)


def check_credentials(context: ServiceContext) -> None:
    """Refuse to start without any usable token outside demo mode."""
    if context.settings.demo or context.settings_token_hash is not None or context.store.active_token_count():
        return
    raise SettingsError(
        f"no API token exists for {context.settings.data_dir}: create one with "
        f"`booth token create --role admin --data {context.settings.data_dir}` (or set BOOTH_ADMIN_TOKEN)"
    )


def recover(context: ServiceContext) -> None:
    """Start-up: jobs, captures and nights a crash left running are failed with the reason (and what an
    interrupted capture or publish wrote is removed); old events pruned."""
    context.worker.recover()
    context.desk.recover()
    context.publisher.sweep_temp_files()
    context.store.fail_running_nights("interrupted: the service stopped during this nightly run")
    context.store.prune_events()


# --------------------------------------------------------------------------------------------
# Errors, limits


def problem(status: int, detail: str, instance: str = "", headers: dict[str, str] | None = None,
            extra: dict[str, Any] | None = None) -> JSONResponse:
    """An RFC 9457 problem+json response."""
    body = {"type": "about:blank", "title": HTTPStatus(status).phrase, "status": status, "detail": detail,
            "instance": instance, **(extra or {})}
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _status_of(error: Exception) -> int:
    for cls in type(error).__mro__:
        if cls in ERROR_STATUS:
            return ERROR_STATUS[cls]
    return HTTPStatus.INTERNAL_SERVER_ERROR


async def _domain_error(request: Request, error: Exception) -> JSONResponse:
    status = _status_of(error)
    headers = {"WWW-Authenticate": "Bearer"} if status == HTTPStatus.UNAUTHORIZED else None
    extra = None
    if isinstance(error, PreviewBusyError):
        headers = {"Retry-After": str(error.retry_after_s)}
    if isinstance(error, CaptureStorageError):
        extra = {"folder": str(error.folder), "free_bytes": error.free_bytes, "needed_bytes": error.needed_bytes}
    return problem(status, str(error), request.url.path, headers, extra)


async def _http_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, StarletteHTTPException)
    return problem(error.status_code, str(error.detail), request.url.path, dict(error.headers or {}))


async def _validation_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, RequestValidationError)
    errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in error.errors()]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    detail = f"{'.'.join(str(part) for part in first['loc'])}: {first['msg']}"
    return problem(HTTPStatus.UNPROCESSABLE_ENTITY, detail, request.url.path, extra={"errors": errors})


class BodyLimitMiddleware:
    """Answer 413 (problem+json) to a request body over ``max_bytes``: at once when the declared
    Content-Length says so, else as soon as the streamed body passes the limit (the app then sees
    the client go away, and whatever it still sends is dropped)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        received, refused, started = 0, False, False

        async def limited_receive() -> Message:
            nonlocal received, refused
            message = await receive()
            if message["type"] == "http.request" and not refused:
                received += len(message.get("body", b""))
                if received > self.max_bytes and not started:
                    refused = True
                    await self._refuse(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if not refused:
                started = started or message["type"] == "http.response.start"
                await send(message)

        await self.app(scope, limited_receive, guarded_send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                           f"the request body is larger than {self.max_bytes} bytes", scope.get("path", ""))
        await response(scope, receive, send)


class HotPathMiddleware:
    """Answer successful ``GET /api/extrinsics`` requests before FastAPI's routing (see
    ``routes.extrinsics.serve_current_fast``): the one route other systems poll, kept cheap."""

    def __init__(self, app: ASGIApp, hot_path: Callable[..., Any]) -> None:
        self.app = app
        self.hot_path = hot_path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == EXTRINSICS_PATH:
            context = getattr(scope["app"].state, "context", None) if "app" in scope else None
            if context is not None and await self.hot_path(scope, receive, send, context):
                return
        await self.app(scope, receive, send)


# --------------------------------------------------------------------------------------------
# The app


async def _stop_tasks(context: ServiceContext, stop: asyncio.Event) -> None:
    stop.set()
    await context.worker.stop_running_job()
    if context.tasks:
        _done, pending = await asyncio.wait(context.tasks, timeout=SHUTDOWN_GRACE_S)
        for task in pending:
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.gather(*pending, return_exceptions=True)
    context.tasks.clear()


def _lifespan(context_factory: Callable[[], ServiceContext], start_worker: bool,
              start_scheduler: bool) -> Callable[[FastAPI], Any]:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        context = app.state.context = await asyncio.to_thread(context_factory)
        stop = asyncio.Event()
        try:
            check_credentials(context)
            context.worker.warm_up()
            await asyncio.to_thread(context.backend.open)
            recover(context)
            if start_worker:
                context.tasks.append(asyncio.create_task(context.worker.run(stop)))
            if start_scheduler and context.schedule is not None:
                scheduler = NightlyScheduler(context.schedule, context.settings.nightly_grace_s, context.store,
                                             lambda slot: start_night(context, slot))
                context.tasks.append(asyncio.create_task(scheduler.run(stop)))
            yield
        finally:
            await _stop_tasks(context, stop)
            await asyncio.to_thread(context.close)

    return lifespan


def create_app(settings: Settings, *, backend: CameraBackend | None = None, start_worker: bool = True,
               start_scheduler: bool = True, context_factory: Callable[[], ServiceContext] | None = None) -> FastAPI:
    """The service as an ASGI app. The store, booth, worker and scheduler start with the app's lifespan.

    ``backend`` replaces the booth the settings name (tests, the demo); ``start_worker=False``
    leaves jobs queued (tests run them with ``app.state.context.worker.run_burst()``).
    """
    from service.routes import ROUTERS  # noqa: PLC0415 - routes import deps, which import this module
    from service.routes.extrinsics import serve_current_fast  # noqa: PLC0415

    factory = context_factory or (lambda: build_context(settings, backend))
    app = FastAPI(title="Booth calibration service", version="1", docs_url="/docs",
                  lifespan=_lifespan(factory, start_worker, start_scheduler),
                  description="Capture the calibration cube, calibrate the booth's cameras, publish versioned "
                              "extrinsics. Every /api route but GET /api/health needs `Authorization: Bearer`.")
    app.state.settings = settings
    for error_class in ERROR_STATUS:
        app.add_exception_handler(error_class, _domain_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    for router in ROUTERS:
        app.include_router(router)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "If-None-Match"])
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(HotPathMiddleware, hot_path=serve_current_fast)
    if (WEB_DIR / "index.html").is_file():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    return app


# --------------------------------------------------------------------------------------------
# Commands (``booth serve``, ``booth demo``, ``booth recalibrate``)

PREVIEW_PATH_MARK = "/preview"  # the access-log path of GET /api/cameras/{serial}/preview
DEMO_SCENARIO = "standard"
DEMO_SEED = 1
DEMO_RECORDINGS = "recordings"


class PreviewAccessFilter(logging.Filter):
    """Keeps camera-preview requests out of the access log: previews show the inside of the booth."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(isinstance(arg, str) and PREVIEW_PATH_MARK in arg for arg in (record.args or ()))


def serve_command(settings: Settings, banner: Sequence[str] = ()) -> int:
    """Run the service with uvicorn until interrupted."""
    import uvicorn  # noqa: PLC0415 - only the serving commands need the server

    store = open_store(settings.database_path)
    try:
        if not settings.demo and settings.admin_token is None and not store.active_token_count():
            raise SettingsError(
                f"no API token exists for {settings.data_dir}: create one first with "
                f"`booth token create --role admin --data {settings.data_dir}`"
            )
    finally:
        store.close()
    print(f"booth service on http://{settings.host}:{settings.port}/ (API docs at /docs), data in {settings.data_dir}")
    for line in banner:
        print(line)
    app = create_app(settings)
    gc.freeze()  # the imports' objects (numpy, open3d, FastAPI) leave the collector's work: shorter pauses
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="info")
    # uvicorn sets up its loggers while building the config: filter after that, before serving
    logging.getLogger("uvicorn.access").addFilter(PreviewAccessFilter())
    uvicorn.Server(config).run()
    return 0


def demo_command(data_dir: Path, host: str | None = None, port: int | None = None) -> int:
    """Render the standard virtual booth under ``data_dir`` if absent, then serve it in demo mode."""
    from cameras.synth import synthesize  # noqa: PLC0415
    from service.auth import create_token  # noqa: PLC0415
    from service.progress import ProgressBar  # noqa: PLC0415
    from service.settings import load_settings  # noqa: PLC0415
    from service.store import Role  # noqa: PLC0415

    recordings = Path(data_dir) / DEMO_RECORDINGS
    if not (recordings / "booth.toml").is_file():
        recordings.parent.mkdir(parents=True, exist_ok=True)
        summary = synthesize(recordings, scenario=DEMO_SCENARIO, seed=DEMO_SEED,
                             progress=ProgressBar(f"rendering {DEMO_SCENARIO}"))
        print(f"rendered {summary.recordings} recordings into {recordings}")
    settings = load_settings(data_dir=Path(data_dir), playback_dir=recordings, demo=True, nightly_cron="",
                             host=host, port=port)
    store = open_store(settings.database_path)
    try:
        _token_id, token = create_token(store, Role.OPERATOR, "demo")
    finally:
        store.close()
    return serve_command(settings, [f"demo operator token (Authorization: Bearer ...): {token}"])


def recalibrate_command(settings: Settings) -> int:
    """``booth recalibrate``: tonight's nightly run, now, in this process; prints what it did and why."""
    from datetime import datetime  # noqa: PLC0415

    from service.nightly import recalibrate_now  # noqa: PLC0415

    context = build_context(settings)
    try:
        context.backend.open()
        record = recalibrate_now(context, datetime.now().astimezone(), context.schedule)
    finally:
        context.close()
    if record is None:
        print("tonight's nightly run has already been done (see GET /api/nightly)")
        return 0
    print(f"nightly {record.slot}: {record.status}; {record.action}: {record.reason}")
    return 0 if record.status in ("succeeded", "skipped") else 1

"""API request and response models (pydantic at the edge; the store's dataclasses stay inside).

Requests are strict (unknown fields are errors); lists come in a ``{"data": [...], "count": N}``
envelope. Conversions from the store's records live here, in one place.
"""

from __future__ import annotations

from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from service.auth import Principal
from service.pipeline import METHODS
from service.problem_types import BLANK, PROBLEM_TYPES, types_for_status
from service.publishing import VersionDiff
from service.readiness import Readiness
from service.store import (
    CurrentRecord,
    EventRecord,
    JobRecord,
    NightlyRunRecord,
    PositionRecord,
    Role,
    SessionRecord,
    TokenRecord,
    VersionRecord,
)

Item = TypeVar("Item")
MAX_HEIGHT_INDEX = 99  # positions are named h<NN>-c<K>
MAX_NAME_LENGTH = 200


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


# -- requests ------------------------------------------------------------------------------------


class SessionCreate(_Request):
    name: str = Field("", max_length=MAX_NAME_LENGTH)


class CaptureRequest(_Request):
    height: int = Field(ge=1, le=MAX_HEIGHT_INDEX, description="cube height index: 1 is h01")


class CalibrateRequest(_Request):
    method: str | None = Field(None, description="calibration method (default: the service's setting)",
                               json_schema_extra={"enum": [*METHODS, None]})  # checked by the worker's enqueue


class TokenCreate(_Request):
    role: Role
    name: str = Field("", max_length=MAX_NAME_LENGTH)


# -- responses -----------------------------------------------------------------------------------


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    current_version: int | None
    booth: str


class CheckOut(BaseModel):
    name: str = Field(description="camera_process, worker, scheduler, database or disk")
    ok: bool
    detail: str


class ReadinessOut(BaseModel):
    """Whether the service can do its work now (200) or not (503), and each check's finding."""

    ready: bool
    checks: list[CheckOut]

    @classmethod
    def of(cls, readiness: Readiness) -> ReadinessOut:
        return cls(ready=readiness.ready, checks=[CheckOut(name=str(check.name), ok=check.ok, detail=check.detail)
                                                  for check in readiness.checks])


class BoothOut(BaseModel):
    """The booth: its cameras by row (top first), the reference camera, the cube, and which cube
    heights the booth can serve (a simulated booth's; empty for the live booth: any)."""

    backend: str
    reference: str
    rows: list[list[str]]
    cube_edge_m: float
    heights: list[int]


class Created(BaseModel):
    id: int


class JobCreated(BaseModel):
    job_id: int


class CameraCapture(BaseModel):
    """One camera's part of a capture."""

    model_config = ConfigDict(extra="allow")

    serial: str
    ok: bool
    file: str | None = None
    frames_kept: int = 0
    depth_fill_rate: float = 0.0
    cube_seen: bool | None = None
    three_faces: bool | None = None
    note: str = ""
    error: str | None = None
    checking: bool = Field(False, description="its cube check (cube_seen, three_faces, note) runs after the "
                           "capture's answer: GET the session, or follow the `capture_check` event, for the result")


class CaptureOut(BaseModel):
    position: str
    height: int
    source: str = ""
    elapsed_s: float = 0.0
    cameras: list[CameraCapture]


class PositionOut(BaseModel):
    name: str
    height: int
    capture: int
    created_at: str
    cameras: list[CameraCapture]

    @classmethod
    def of(cls, record: PositionRecord) -> PositionOut:
        return cls(name=record.name, height=record.height, capture=record.capture, created_at=record.created_at,
                   cameras=[CameraCapture.model_validate(c) for c in record.cameras])


class SessionOut(BaseModel):
    id: int
    kind: str
    name: str
    created_at: str
    positions: list[PositionOut] = []

    @classmethod
    def of(cls, record: SessionRecord, positions: list[PositionRecord] | None = None) -> SessionOut:
        return cls(id=record.id, kind=record.kind, name=record.name, created_at=record.created_at,
                   positions=[PositionOut.of(p) for p in positions or []])


class JobOut(BaseModel):
    id: int
    kind: str
    session_id: int | None
    method: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    stage: str
    progress: float
    cancel_requested: bool
    version: int | None
    error: str | None
    outcome: dict[str, Any]
    created_at: str
    started_at: str | None
    finished_at: str | None

    @classmethod
    def of(cls, job: JobRecord) -> JobOut:
        return cls(id=job.id, kind=job.kind, session_id=job.session_id, method=job.method, status=job.status.value,
                   stage=job.stage, progress=job.progress, cancel_requested=job.cancel_requested,
                   version=job.version, error=job.error, outcome=job.outcome, created_at=job.created_at,
                   started_at=job.started_at, finished_at=job.finished_at)


class VersionOut(BaseModel):
    version: int
    created_at: str
    method: str
    origin: str
    job_id: int | None
    session_id: int | None
    current: bool
    gate_passed: bool
    gate_reasons: list[str]
    sha256: str

    @classmethod
    def of(cls, record: VersionRecord, current: CurrentRecord | None) -> VersionOut:
        return cls(version=record.version, created_at=record.created_at, method=record.method, origin=record.origin,
                   job_id=record.job_id, session_id=record.session_id,
                   current=current is not None and current.version == record.version,
                   gate_passed=record.gate_passed, gate_reasons=list(record.gate_reasons), sha256=record.sha256)


class CameraChangeOut(BaseModel):
    serial: str
    translation_mm: float
    rotation_deg: float


class DiffOut(BaseModel):
    a: int
    b: int
    cameras: list[CameraChangeOut]
    only_in_a: list[str]
    only_in_b: list[str]

    @classmethod
    def of(cls, diff: VersionDiff) -> DiffOut:
        return cls(a=diff.a, b=diff.b, only_in_a=list(diff.only_in_a), only_in_b=list(diff.only_in_b),
                   cameras=[CameraChangeOut(serial=c.serial, translation_mm=c.translation_mm,
                                            rotation_deg=c.rotation_deg) for c in diff.cameras])


class CameraResidualsOut(BaseModel):
    """One camera's histogram of point-to-model distances (see ``calibration.model_residuals``)."""

    serial: str
    row: int
    col: int
    counts: list[int] = Field(description="points per bin of bin_edges_mm; the last bin also holds those beyond")
    median_mm: float
    p95_mm: float
    points: int = Field(description="face points measured, the sum of counts")
    observations: int = Field(description="the camera's observations the calibration used")


class ResidualsOut(BaseModel):
    """Point-to-model distances per calibrated camera: each used face point, depth-corrected and
    mapped into the reference frame, to the surface of the solved cube at its position."""

    bin_edges_mm: list[float] = Field(description="shared by every camera: 0 to the cameras' median 99th "
                                                  "percentile (rounded up to 0.5 mm), equal bins")
    cameras: list[CameraResidualsOut]


class CloudCameraOut(BaseModel):
    serial: str
    colour: list[int] = Field(description="r, g, b (0-255) of this camera's points")


class CloudOut(BaseModel):
    """The cube face points of every calibrated camera merged in the reference frame (subsampled)."""

    frame: Literal["reference"]
    units: Literal["metres"]
    positions: list[list[float]] = Field(description="[x, y, z] per point, metres")
    colours: list[list[int]] = Field(description="[r, g, b] per point, 0-255: one colour per camera")
    cameras: list[CloudCameraOut]


class Activated(BaseModel):
    version: int
    current: bool = True
    reason: str


class CameraOut(BaseModel):
    serial: str
    row: int | None
    col: int | None
    state: str
    connected: bool
    last_frame_time_s: float | None
    dropped_frames: int
    temperature_c: float | None
    detail: str  # what is wrong with the camera ("" when nothing is)
    action: str = ""  # what to do about it


class TokenOut(BaseModel):
    id: str
    role: Role
    name: str
    created_at: str
    revoked_at: str | None

    @classmethod
    def of(cls, record: TokenRecord) -> TokenOut:
        return cls(id=record.id, role=record.role, name=record.name, created_at=record.created_at,
                   revoked_at=record.revoked_at)


class TokenCreated(BaseModel):
    id: str
    role: Role
    token: str = Field(description="shown once; only its hash is stored")


class WhoAmI(BaseModel):
    token_id: str
    role: Role

    @classmethod
    def of(cls, principal: Principal) -> WhoAmI:
        return cls(token_id=principal.token_id, role=principal.role)


class NightlyRunOut(BaseModel):
    slot: str
    status: str
    action: str
    reason: str
    details: dict[str, Any]
    session_id: int | None
    job_id: int | None
    version: int | None
    started_at: str
    finished_at: str | None

    @classmethod
    def of(cls, record: NightlyRunRecord) -> NightlyRunOut:
        return cls(slot=record.slot, status=record.status, action=record.action, reason=record.reason,
                   details=record.details, session_id=record.session_id, job_id=record.job_id,
                   version=record.version, started_at=record.started_at, finished_at=record.finished_at)


class EventOut(BaseModel):
    id: int
    at: str
    kind: str
    data: dict[str, Any]

    @classmethod
    def of(cls, event: EventRecord) -> EventOut:
        return cls(id=event.id, at=event.at, kind=event.kind, data=event.data)


class Page(BaseModel, Generic[Item]):
    """A list in the ``data`` + ``count`` envelope."""

    data: list[Item]
    count: int

    @classmethod
    def of(cls, items: list[Item]) -> Page[Item]:
        return cls(data=items, count=len(items))


# -- errors --------------------------------------------------------------------------------------


class Problem(BaseModel):
    """An error as every route answers it: RFC 9457 ``application/problem+json``."""

    type: str = Field("about:blank", description="the kind of problem: a `/problems/<slug>` reference (its page "
                      "says what it means) or `about:blank` for errors of HTTP itself",
                      json_schema_extra={"enum": [BLANK, *(kind.uri for kind in PROBLEM_TYPES)]})
    title: str
    status: int
    detail: str
    instance: str = ""
    errors: list[dict[str, Any]] | None = Field(None, description="each validation error (422 only)")
    folder: str | None = Field(None, description="the folder whose disk is too full (507 only)")
    free_bytes: int | None = Field(None, description="its free space (507 only)")
    needed_bytes: int | None = Field(None, description="what the capture needs (507 only)")


PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_DESCRIPTIONS = {
    400: "a state-changing request with a Host header that is not the service's",
    401: "no bearer token, or an unknown or revoked one",
    403: "the token's role may not do this, or a state-changing request from a foreign Origin",
    404: "no such session, job, version, camera or token",
    409: "conflicts with what is running or done (a capture or nightly run in progress, a finished job, a "
         "height a simulated booth cannot serve, ...)",
    413: "the request body is larger than the service's limit",
    422: "a malformed path, query, header or body (each error listed), or an unknown method",
    503: "the booth could not capture or preview now: no camera delivered frames, the cameras are busy or "
         "the camera process is restarting",
    507: "the data folder's disk has too little free space for the capture (names the folder and the bytes)",
}


def _description(status: int) -> str:
    kinds = ", ".join(f"`{kind.uri}`" for kind in types_for_status(status))
    return f"{PROBLEM_DESCRIPTIONS[status]} (type {kinds})" if kinds else PROBLEM_DESCRIPTIONS[status]


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these error statuses, each a Problem document naming its possible types."""
    schema = Problem.model_json_schema()
    return {status: {"description": _description(status), "content": {PROBLEM_MEDIA_TYPE: {"schema": schema}}}
            for status in statuses}


READ_ERRORS = problem_responses(401, 403, 422)  # every protected route
WRITE_ERRORS = problem_responses(400, 401, 403, 413, 422)  # every protected state-changing route

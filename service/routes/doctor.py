"""``GET /api/doctor``: the booth's health checks on the service's own cameras (``booth doctor`` asks this)."""

from __future__ import annotations

import threading
from typing import Literal

from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel

from cameras.doctor import NETWORK_LINK_MB_S, WINDOW_S
from service.deps import ContextDep, OperatorDep
from service.doctor import DoctorDesk
from service.schemas import READ_ERRORS

router = APIRouter(prefix="/api", tags=["doctor"], responses=READ_ERRORS)
NO_STORE = {"Cache-Control": "no-store"}  # the booth's state now: never a cached one
MAX_WINDOW_S = 30.0
_desk_lock = threading.Lock()

Verdict = Literal["ok", "warn", "fail"]


class FindingOut(BaseModel):
    severity: Verdict
    check: str
    detail: str
    fix: str


class SurfaceOut(BaseModel):
    depth_m: float
    share: float
    angle_deg: float
    rms_m: float
    expected_rms_m: float
    subpixel_rms_px: float
    points: int


class CameraCheckOut(BaseModel):
    serial: str
    row: int | None
    col: int | None
    host: str | None
    link: str
    name: str
    firmware: str
    recommended_firmware: str
    state: str
    requested: str
    depth_size: str
    color_size: str
    fps: float | None
    dropped_frames: int
    incomplete_framesets: int
    restarts: int
    temperature_c: float | None
    fill_rate: float | None
    surface: SurfaceOut | None
    clock_offset_ms: float | None
    timestamp_domain: str
    findings: list[FindingOut]
    verdict: Verdict


class HostCheckOut(BaseModel):
    name: str
    link: str
    cameras: list[str]
    planned_mb_s: float
    in_use_mb_s: float
    budget_mb_s: float | None
    clock_offset_ms: float | None
    findings: list[FindingOut]
    verdict: Verdict


class DoctorReportOut(BaseModel):
    verdict: Verdict
    created_at: str
    window_s: float
    backend: str
    source: str
    findings: list[FindingOut]
    cameras: list[CameraCheckOut]
    hosts: list[HostCheckOut]


def _desk(request: Request, context: ContextDep) -> DoctorDesk:
    with _desk_lock:
        desk = getattr(request.app.state, "doctor", None)
        if desk is None or desk.backend is not context.backend:
            desk = request.app.state.doctor = DoctorDesk(context.backend)
        return desk


@router.get("/doctor")
def doctor(request: Request, response: Response, _: OperatorDep, context: ContextDep,
           window_s: float = Query(WINDOW_S, ge=1.0, le=MAX_WINDOW_S, description="seconds the streams are watched"),
           link_mb_s: float = Query(NETWORK_LINK_MB_S, gt=0, le=10_000,
                                    description="MB/s one camera host's network carries (1 GbE: about 110)"),
           ) -> DoctorReportOut:
    """Every camera's link, firmware, achieved stream, drops, temperature, fill rate and flatness, every
    host's bandwidth and clock offset, each with a verdict and the fix. Takes ``window_s`` seconds on a
    live booth; a request while a check runs gets that check's report."""
    report = _desk(request, context).check(window_s, link_mb_s)
    response.headers.update(NO_STORE)
    return DoctorReportOut.model_validate(report.to_dict())

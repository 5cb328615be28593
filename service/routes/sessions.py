"""Capture sessions: create, list, get; capture a position; start a calibration."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, status

from cameras.errors import HeightUnavailableError
from service.deps import ContextDep, DeskDep, OperatorDep, StoreDep
from service.routes.params import RowId
from service.schemas import (
    READ_ERRORS,
    WRITE_ERRORS,
    CalibrateRequest,
    CaptureOut,
    CaptureRequest,
    Created,
    JobCreated,
    Page,
    SessionCreate,
    SessionOut,
    problem_responses,
)
from service.simulated_booth import booth_heights
from service.worker import enqueue_calibration

router = APIRouter(prefix="/api/sessions", tags=["sessions"], responses=READ_ERRORS)
IDEMPOTENCY_KEY_MAX = 200  # characters


@router.post("", status_code=status.HTTP_201_CREATED, responses=WRITE_ERRORS)
def create_session(_: OperatorDep, desk: DeskDep, body: SessionCreate | None = None) -> Created:
    return Created(id=desk.create_session("full", (body or SessionCreate()).name).id)


@router.get("")
def list_sessions(_: OperatorDep, store: StoreDep) -> Page[SessionOut]:
    return Page.of([SessionOut.of(session) for session in store.sessions()])


@router.get("/{session_id}", responses=problem_responses(404))
def get_session(session_id: RowId, _: OperatorDep, store: StoreDep) -> SessionOut:
    return SessionOut.of(store.session(session_id), store.positions(session_id))


@router.post("/{session_id}/captures", status_code=status.HTTP_201_CREATED,
             responses={**WRITE_ERRORS, **problem_responses(404, 409, 503, 507)})
def capture(
    session_id: RowId,
    body: CaptureRequest,
    _: OperatorDep,
    desk: DeskDep,
    idempotency_key: Annotated[str | None, Header(max_length=IDEMPOTENCY_KEY_MAX)] = None,
) -> CaptureOut:
    served = booth_heights(desk.backend)  # a simulated booth's (GET /api/booth); empty: the live booth, any
    if served and body.height not in served:
        raise HeightUnavailableError(body.height, f"capture of height {body.height}: this booth serves heights "
                                     f"{', '.join(map(str, served))}")
    return CaptureOut.model_validate(desk.capture_once(session_id, body.height, idempotency_key))


@router.post("/{session_id}/calibrate", status_code=status.HTTP_202_ACCEPTED,
             responses={**WRITE_ERRORS, **problem_responses(404, 409)})
def calibrate(session_id: RowId, _: OperatorDep, context: ContextDep,
              body: CalibrateRequest | None = None) -> JobCreated:
    method = (body.method if body else None) or context.worker.config.method
    job = enqueue_calibration(context.store, session_id, method)
    context.worker.wake()
    return JobCreated(job_id=job.id)

"""Nightly runs: what each night did and why; run one now."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, status

from service.deps import ContextDep, OperatorDep, StoreDep
from service.nightly import start_night
from service.schemas import READ_ERRORS, WRITE_ERRORS, NightlyRunOut, Page, problem_responses
from service.store import ConflictError

router = APIRouter(prefix="/api/nightly", tags=["nightly"], responses=READ_ERRORS)


@router.get("")
def list_runs(_: OperatorDep, store: StoreDep) -> Page[NightlyRunOut]:
    return Page.of([NightlyRunOut.of(run) for run in reversed(store.nights())])


@router.post("/run", status_code=status.HTTP_202_ACCEPTED, responses={**WRITE_ERRORS, **problem_responses(409)})
def run_now(_: OperatorDep, context: ContextDep) -> NightlyRunOut:
    slot = f"manual {datetime.now().astimezone().isoformat(timespec='seconds')}"
    record = start_night(context, slot)
    if record is None:
        raise ConflictError(f"a nightly run for {slot} already exists")
    return NightlyRunOut.of(record)

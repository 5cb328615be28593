"""Jobs: list, get, cancel."""

from __future__ import annotations

from fastapi import APIRouter, status

from service.deps import OperatorDep, StoreDep
from service.routes.params import RowId
from service.schemas import READ_ERRORS, WRITE_ERRORS, JobOut, Page, problem_responses

router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=READ_ERRORS)


@router.get("")
def list_jobs(_: OperatorDep, store: StoreDep) -> Page[JobOut]:
    return Page.of([JobOut.of(job) for job in store.jobs()])


@router.get("/{job_id}", responses=problem_responses(404))
def get_job(job_id: RowId, _: OperatorDep, store: StoreDep) -> JobOut:
    return JobOut.of(store.job(job_id))


@router.post("/{job_id}/cancel", status_code=status.HTTP_202_ACCEPTED,
             responses={**WRITE_ERRORS, **problem_responses(404, 409)})
def cancel_job(job_id: RowId, _: OperatorDep, store: StoreDep) -> JobOut:
    job = store.request_cancel(job_id)
    store.add_event("job", {"job_id": job.id, "status": job.status, "cancel_requested": True})
    return JobOut.of(job)

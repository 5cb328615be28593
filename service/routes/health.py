"""``GET /api/health`` (liveness) and ``GET /api/ready`` (readiness): the routes without a token,
for monitors, the container's HEALTHCHECK and load balancers. They tell nothing of the booth's
scans: a version number, the booth's kind, and which of the service's own parts work."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.deps import ContextDep
from service.readiness import check_readiness
from service.schemas import Health, ReadinessOut

router = APIRouter(prefix="/api", tags=["health"])
READY_RESPONSES = {503: {"model": ReadinessOut, "description": "a check failed (each check says why)"}}


@router.get("/health")
async def health(context: ContextDep) -> Health:
    current = context.store.current()
    return Health(current_version=current.version if current else None, booth=context.backend.name)


@router.get("/ready", response_model=ReadinessOut, responses=READY_RESPONSES)
def ready(context: ContextDep) -> JSONResponse:
    """200 when the camera process, the worker (and scheduler) run, the database is writable and the
    data folder's disk has ``min_free_bytes`` free; 503 otherwise, naming what failed."""
    readiness = check_readiness(context)
    return JSONResponse(ReadinessOut.of(readiness).model_dump(), status_code=200 if readiness.ready else 503)

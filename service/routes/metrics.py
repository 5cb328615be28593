"""``GET /metrics``: Prometheus' text format, for a scraper holding a reader token.

The figures are about cameras, jobs and disks, never images; still they name the booth's cameras
and its state, so, like every route but the health checks, they need a token: a reader token is
enough (Prometheus' ``authorization: {type: Bearer, credentials_file: ...}``), and gives the
scraper nothing it could change.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Response

from service.deps import ContextDep, ReaderDep
from service.metrics import render_metrics
from service.schemas import READ_ERRORS

router = APIRouter(tags=["metrics"], responses=READ_ERRORS)
METRICS_RESPONSES = {200: {"content": {"text/plain": {}, "application/openmetrics-text": {}},
                           "description": "Prometheus' text format (or OpenMetrics, as the Accept header asks)"}}


@router.get("/metrics", response_class=Response, responses=METRICS_RESPONSES)
def metrics(_: ReaderDep, context: ContextDep, accept: Annotated[str | None, Header()] = None) -> Response:
    """Cameras (up, state, last frame age, dropped frames, resets, held-out error, nightly drift), jobs by
    kind and status with a duration histogram, free disk, readiness and the current version."""
    body, content_type = render_metrics(context, accept or "")
    return Response(body, media_type=content_type, headers={"Cache-Control": "no-store"})

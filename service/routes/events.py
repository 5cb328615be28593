"""``GET /api/events``: Server-Sent Events for capture, job, version and nightly progress."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from service.deps import OperatorDep, StoreDep
from service.events import event_stream, start_after
from service.schemas import READ_ERRORS

SQLITE_MAX_INTEGER = 2**63 - 1  # event ids are SQLite integers: a larger "after" is a 422, not a 500
router = APIRouter(prefix="/api", tags=["events"], responses=READ_ERRORS)


@router.get("/events", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}}, "description": "event stream"}})
async def events(
    request: Request,
    _: OperatorDep,
    store: StoreDep,
    after: Annotated[int | None, Query(ge=0, le=SQLITE_MAX_INTEGER)] = None,
    follow: bool = True,
    last_event_id: Annotated[str | None, Header()] = None,
) -> StreamingResponse:
    start = start_after(store, after, last_event_id)
    return StreamingResponse(event_stream(store, start, follow, request.is_disconnected),
                             media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

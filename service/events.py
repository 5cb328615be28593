"""Server-Sent Events at ``/api/events``: the events table, streamed as it grows.

Events are rows written by whichever process made them (server, job process, ``booth
recalibrate``), so the stream polls the table. ``Last-Event-ID`` (or ``?after=``) resumes a
stream; ``?follow=false`` returns what is there and ends (scripts, tests). Events carry progress
and outcomes only, never images.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Awaitable, Callable

from service.store import EventRecord, Store

POLL_INTERVAL_S = 0.5  # how soon a following stream sees a new event
HEARTBEAT_S = 15.0  # a comment line this often keeps proxies from closing an idle stream
BATCH = 200  # events read per query


def format_event(event: EventRecord) -> str:
    """One event in the text/event-stream format."""
    payload = json.dumps({"id": event.id, "at": event.at, "kind": event.kind, "data": event.data})
    return f"id: {event.id}\nevent: {event.kind}\ndata: {payload}\n\n"


def start_after(store: Store, after: int | None, last_event_id: str | None) -> int:
    """Where a stream starts: ``after``, else the Last-Event-ID, else now (only new events)."""
    if after is not None:
        return after
    if last_event_id and last_event_id.strip().isdigit():
        return int(last_event_id)
    return store.last_event_id()


async def event_stream(store: Store, after: int, follow: bool,
                       disconnected: Callable[[], Awaitable[bool]]) -> AsyncIterator[str]:
    """Events after id ``after``; with ``follow`` it waits for more until the client goes away."""
    last, idle_s = after, 0.0
    while True:
        events = store.events_after(last, BATCH)
        for event in events:
            last = event.id
            yield format_event(event)
        if events:
            idle_s = 0.0
            continue
        if not follow or await disconnected():
            return
        await asyncio.sleep(POLL_INTERVAL_S)
        idle_s += POLL_INTERVAL_S
        if idle_s >= HEARTBEAT_S:
            idle_s = 0.0
            yield ": keep-alive\n\n"

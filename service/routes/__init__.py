"""One router per resource (authentication and the Host/Origin check come with each route's role)."""

from __future__ import annotations

from service.routes import (
    booth,
    calibrations,
    cameras,
    events,
    extrinsics,
    health,
    jobs,
    metrics,
    nightly,
    problems,
    sessions,
    tokens,
)

ROUTERS = tuple(module.router for module in (extrinsics, health, tokens, booth, cameras, sessions, jobs,
                                              calibrations, events, nightly, problems, metrics))

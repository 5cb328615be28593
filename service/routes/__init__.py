"""One router per resource (authentication and the Host/Origin check come with each route's role)."""

from __future__ import annotations

from service.routes import (
    booth,
    calibrations,
    cameras,
    doctor,
    events,
    exports,
    extrinsics,
    health,
    jobs,
    metrics,
    nightly,
    problems,
    sessions,
    tokens,
)

ROUTERS = tuple(module.router for module in (exports, extrinsics, health, tokens, booth, cameras, sessions, jobs,
                                              calibrations, events, nightly, problems, metrics, doctor))

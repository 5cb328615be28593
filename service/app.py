"""The FastAPI application: ``create_app(settings)`` composes the service; nothing is built at import.

It wires the composition root (``service/context.py``) into the routes (one router per resource,
``service/routes``), the problem+json error handlers (``service/problems.py``), the middleware
(``service/middleware.py``) and the operator page (``service/operator_page.py``), and runs the
worker and the nightly scheduler beside the server for the app's lifespan.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware

from cameras.interface import CameraBackend
from service import systemd
from service.api_docs import add_api_docs
from service.context import ServiceContext, build_context, check_credentials, recover
from service.middleware import BodyLimitMiddleware, HotPathMiddleware
from service.nightly import NightlyScheduler, start_night
from service.operator_page import mount_operator_page
from service.problems import add_problem_handlers
from service.readiness import SCHEDULER_TASK, WORKER_TASK, watchdog_loop
from service.routes import ROUTERS
from service.routes.extrinsics import serve_current_fast
from service.settings import Settings
from service.worker import SHUTDOWN_GRACE_S


async def _stop_tasks(context: ServiceContext, stop: asyncio.Event) -> None:
    stop.set()
    await context.worker.stop_running_job()
    if context.tasks:
        _done, pending = await asyncio.wait(context.tasks, timeout=SHUTDOWN_GRACE_S)
        for task in pending:
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.gather(*pending, return_exceptions=True)
    context.tasks.clear()


def _lifespan(context_factory: Callable[[], ServiceContext], start_worker: bool,
              start_scheduler: bool) -> Callable[[FastAPI], Any]:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        context = app.state.context = await asyncio.to_thread(context_factory)
        stop = asyncio.Event()
        try:
            check_credentials(context)
            context.worker.warm_up()
            await asyncio.to_thread(context.backend.open)
            recover(context)
            if start_worker:
                context.tasks.append(asyncio.create_task(context.worker.run(stop), name=WORKER_TASK))
            if start_scheduler and context.schedule is not None:
                scheduler = NightlyScheduler(context.schedule, context.settings.nightly_grace_s, context.store,
                                             lambda slot: start_night(context, slot))
                context.tasks.append(asyncio.create_task(scheduler.run(stop), name=SCHEDULER_TASK))
            watchdog_s = systemd.watchdog_interval_s()
            if watchdog_s is not None:  # run by systemd with WatchdogSec=
                context.tasks.append(asyncio.create_task(watchdog_loop(context, watchdog_s, stop), name="watchdog"))
            yield
        finally:
            await _stop_tasks(context, stop)
            await asyncio.to_thread(context.close)

    return lifespan


def create_app(settings: Settings, *, backend: CameraBackend | None = None, start_worker: bool = True,
               start_scheduler: bool = True, context_factory: Callable[[], ServiceContext] | None = None) -> FastAPI:
    """The service as an ASGI app. The store, booth, worker and scheduler start with the app's lifespan.

    ``backend`` replaces the booth the settings name (tests, the demo); ``start_worker=False``
    leaves jobs queued (tests run them with ``app.state.context.worker.run_burst()``).
    """
    factory = context_factory or (lambda: build_context(settings, backend))
    app = FastAPI(title="Booth calibration service", version="1", docs_url=None, redoc_url=None,
                  lifespan=_lifespan(factory, start_worker, start_scheduler),
                  description="Capture the calibration cube, calibrate the booth's cameras, publish versioned "
                              "extrinsics. Every /api route but GET /api/health needs `Authorization: Bearer`.")
    app.state.settings = settings
    add_problem_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    add_api_docs(app)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "If-None-Match"])
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(HotPathMiddleware, hot_path=serve_current_fast)
    mount_operator_page(app)
    return app

"""ASGI middleware: the request-body limit, and the fast path of ``GET /api/extrinsics``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problem_types import BODY_TOO_LARGE
from service.problems import problem

EXTRINSICS_PATH = "/api/extrinsics"


class BodyLimitMiddleware:
    """Answer 413 (problem+json) to a request body over ``max_bytes``: at once when the declared
    Content-Length says so, else as soon as the streamed body passes the limit (the app then sees
    the client go away, and whatever it still sends is dropped)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        received, refused, started = 0, False, False

        async def limited_receive() -> Message:
            nonlocal received, refused
            message = await receive()
            if message["type"] == "http.request" and not refused:
                received += len(message.get("body", b""))
                if received > self.max_bytes and not started:
                    refused = True
                    await self._refuse(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if not refused:
                started = started or message["type"] == "http.response.start"
                await send(message)

        await self.app(scope, limited_receive, guarded_send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem(BODY_TOO_LARGE,
                           f"the request body is larger than {self.max_bytes} bytes", scope.get("path", ""))
        await response(scope, receive, send)


class HotPathMiddleware:
    """Answer successful ``GET /api/extrinsics`` requests before FastAPI's routing (see
    ``routes.extrinsics.serve_current_fast``): the one route other systems poll, kept cheap."""

    def __init__(self, app: ASGIApp, hot_path: Callable[..., Any]) -> None:
        self.app = app
        self.hot_path = hot_path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == EXTRINSICS_PATH:
            context = getattr(scope["app"].state, "context", None) if "app" in scope else None
            if context is not None and await self.hot_path(scope, receive, send, context):
                return
        await self.app(scope, receive, send)

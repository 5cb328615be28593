"""Errors as HTTP: every domain error's status in one table, and RFC 9457 problem+json bodies for
domain errors, HTTP errors and request validation errors alike."""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cameras.capture import CaptureStorageError
from cameras.errors import CameraError
from service.auth import AuthenticationError, BadHostError, CrossOriginError, PermissionDeniedError
from service.errors import (
    CaptureBusyError,
    CaptureFailedError,
    IdempotencyMismatchError,
)
from service.publishing import PublishError
from service.store import ConflictError, NotFoundError, StoreError
from service.worker import UnknownMethodError

PROBLEM_JSON = "application/problem+json"

# Every domain error and the HTTP status it becomes: the one table.
ERROR_STATUS: dict[type[Exception], int] = {
    AuthenticationError: 401,
    PermissionDeniedError: 403,
    CrossOriginError: 403,
    BadHostError: 400,
    NotFoundError: 404,
    ConflictError: 409,
    CaptureBusyError: 409,
    IdempotencyMismatchError: 422,
    UnknownMethodError: 422,
    CaptureFailedError: 503,
    CameraError: 503,
    CaptureStorageError: 507,
    PublishError: 500,
    StoreError: 500,
}


def problem(status: int, detail: str, instance: str = "", headers: dict[str, str] | None = None,
            extra: dict[str, Any] | None = None) -> JSONResponse:
    """An RFC 9457 problem+json response."""
    body = {"type": "about:blank", "title": HTTPStatus(status).phrase, "status": status, "detail": detail,
            "instance": instance, **(extra or {})}
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _status_of(error: Exception) -> int:
    for cls in type(error).__mro__:
        if cls in ERROR_STATUS:
            return ERROR_STATUS[cls]
    return HTTPStatus.INTERNAL_SERVER_ERROR


async def _domain_error(request: Request, error: Exception) -> JSONResponse:
    status = _status_of(error)
    headers = {"WWW-Authenticate": "Bearer"} if status == HTTPStatus.UNAUTHORIZED else None
    extra = None
    if isinstance(error, CaptureStorageError):
        extra = {"folder": str(error.folder), "free_bytes": error.free_bytes, "needed_bytes": error.needed_bytes}
    return problem(status, str(error), request.url.path, headers, extra)


async def _http_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, StarletteHTTPException)
    return problem(error.status_code, str(error.detail), request.url.path, dict(error.headers or {}))


async def _validation_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, RequestValidationError)
    errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in error.errors()]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    detail = f"{'.'.join(str(part) for part in first['loc'])}: {first['msg']}"
    return problem(HTTPStatus.UNPROCESSABLE_ENTITY, detail, request.url.path, extra={"errors": errors})


def add_problem_handlers(app: FastAPI) -> None:
    """Answer every domain error of the table, every HTTP error and every validation error as problem+json."""
    for error_class in ERROR_STATUS:
        app.add_exception_handler(error_class, _domain_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)

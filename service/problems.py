"""Errors as HTTP: every domain error's kind of problem (``service/problem_types.py``: type URI and
status) in one table, and RFC 9457 problem+json bodies for domain errors, HTTP errors and request
validation errors alike."""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from cameras.capture import CaptureStorageError
from cameras.errors import CameraError, HeightUnavailableError
from service import problem_types as kinds
from service.auth import AuthenticationError, BadHostError, CrossOriginError, PermissionDeniedError
from service.errors import (
    CaptureBusyError,
    CaptureFailedError,
    IdempotencyMismatchError,
)
from service.problem_types import BLANK, ProblemType
from service.publishing import PublishError
from service.store import ConflictError, NotFoundError, StoreError
from service.worker import UnknownMethodError

PROBLEM_JSON = "application/problem+json"

# Every domain error and the kind of problem (type, status) it becomes: the one table.
ERROR_PROBLEMS: dict[type[Exception], ProblemType] = {
    AuthenticationError: kinds.UNAUTHENTICATED,
    PermissionDeniedError: kinds.FORBIDDEN,
    CrossOriginError: kinds.CROSS_ORIGIN,
    BadHostError: kinds.BAD_HOST,
    NotFoundError: kinds.NOT_FOUND,
    ConflictError: kinds.CONFLICT,
    CaptureBusyError: kinds.CAPTURE_BUSY,
    HeightUnavailableError: kinds.HEIGHT_UNAVAILABLE,
    IdempotencyMismatchError: kinds.IDEMPOTENCY_MISMATCH,
    UnknownMethodError: kinds.UNKNOWN_METHOD,
    CaptureFailedError: kinds.CAPTURE_FAILED,
    CameraError: kinds.CAMERA_UNAVAILABLE,
    CaptureStorageError: kinds.INSUFFICIENT_STORAGE,
    PublishError: kinds.PUBLISH_FAILED,
    StoreError: kinds.STORAGE_ERROR,
}


def problem(kind: ProblemType | int, detail: str, instance: str = "", headers: dict[str, str] | None = None,
            extra: dict[str, Any] | None = None) -> JSONResponse:
    """An RFC 9457 problem+json response of a kind of ours, or (a bare status) of HTTP's ``about:blank``."""
    if isinstance(kind, ProblemType):
        status, type_uri, title = kind.status, kind.uri, kind.title
    else:
        status, type_uri, title = kind, BLANK, HTTPStatus(kind).phrase
    body = {"type": type_uri, "title": title, "status": status, "detail": detail, "instance": instance,
            **(extra or {})}
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def problem_of(error: Exception) -> ProblemType | None:
    """The kind of problem ``error`` is (its nearest class in the table), None for an unexpected one."""
    for cls in type(error).__mro__:
        if cls in ERROR_PROBLEMS:
            return ERROR_PROBLEMS[cls]
    return None


async def _domain_error(request: Request, error: Exception) -> JSONResponse:
    kind = problem_of(error) or HTTPStatus.INTERNAL_SERVER_ERROR
    headers = {"WWW-Authenticate": "Bearer"} if kind is kinds.UNAUTHENTICATED else None
    extra = None
    if isinstance(error, CaptureStorageError):
        extra = {"folder": str(error.folder), "free_bytes": error.free_bytes, "needed_bytes": error.needed_bytes}
    return problem(kind, str(error), request.url.path, headers, extra)


async def _http_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, StarletteHTTPException)
    return problem(error.status_code, str(error.detail), request.url.path, dict(error.headers or {}))


async def _validation_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, RequestValidationError)
    errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in error.errors()]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    detail = f"{'.'.join(str(part) for part in first['loc'])}: {first['msg']}"
    return problem(kinds.INVALID_REQUEST, detail, request.url.path, extra={"errors": errors})


def add_problem_handlers(app: FastAPI) -> None:
    """Answer every domain error of the table, every HTTP error and every validation error as problem+json."""
    for error_class in ERROR_PROBLEMS:
        app.add_exception_handler(error_class, _domain_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)

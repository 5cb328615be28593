"""Published extrinsics: current (ETag, If-None-Match, json or calibmarker), by version, history,
diff between versions, and activation (rollback)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Literal

from fastapi import APIRouter, Header, Response, status
from starlette.datastructures import Headers
from starlette.types import Receive, Scope, Send

from service.auth import AuthError, authenticate, bearer_token
from service.deps import ContextDep, OperatorDep, PublisherDep, ReaderDep, StoreDep
from service.publishing import PublishedVersion, diff_documents
from service.routes.params import RowId, VersionQuery
from service.schemas import READ_ERRORS, WRITE_ERRORS, Activated, DiffOut, Page, VersionOut, problem_responses
from service.store import NotFoundError, Role, StoreError

if TYPE_CHECKING:
    from service.context import ServiceContext

router = APIRouter(prefix="/api/extrinsics", tags=["extrinsics"], responses=READ_ERRORS)
Format = Literal["json", "calibmarker"]
CACHE_CONTROL = "no-cache"  # clients may keep a copy but must revalidate (cheap: 304 on a matching ETag)
DOCUMENT_RESPONSES = {200: {"content": {"application/json": {}, "text/plain": {}},
                            "description": "the extrinsics document (DESIGN.md section 3) or calibrationFile.cfg"},
                      304: {"description": "If-None-Match names this version's ETag"},
                      **problem_responses(404)}


def etag_matches(if_none_match: str | None, etag: str) -> bool:
    """Whether an If-None-Match header names ``etag`` (weak or strong) or is ``*``."""
    if not if_none_match:
        return False
    tags = {tag.strip().removeprefix("W/") for tag in if_none_match.split(",")}
    return "*" in tags or etag in tags


def document_response(version: PublishedVersion, fmt: Format, if_none_match: str | None) -> Response:
    """A version as JSON or calibmarker, with its ETag; 304 when If-None-Match names it."""
    etag = version.etag if fmt == "json" else f'{version.etag[:-1]}-calibmarker"'
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL, "X-Calibration-Version": str(version.record.version)}
    if etag_matches(if_none_match, etag):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    if fmt == "calibmarker":
        return Response(version.calibmarker(), media_type="text/plain; charset=utf-8", headers=headers)
    return Response(version.text, media_type="application/json", headers=headers)


@router.get("", response_class=Response, responses=DOCUMENT_RESPONSES)
async def current_extrinsics(
    _: ReaderDep,
    context: ContextDep,
    format: Format = "json",
    if_none_match: Annotated[str | None, Header()] = None,
) -> Response:
    current = context.publisher.current()
    if current is None:
        raise NotFoundError("no calibration has been published yet")
    return document_response(current, format, if_none_match)


FAST_FORMATS: dict[bytes, Format] = {b"": "json", b"format=json": "json", b"format=calibmarker": "calibmarker"}


async def serve_current_fast(scope: Scope, receive: Receive, send: Send, context: ServiceContext) -> bool:
    """``GET /api/extrinsics`` without FastAPI's routing and dependency solving, for the hot path.

    Only the successful case is answered here (a reader token, a current version); anything else
    returns False and the route above answers it, errors included, so both behave the same.
    """
    fmt = FAST_FORMATS.get(scope.get("query_string", b""))
    headers = Headers(scope=scope)
    if fmt is None:
        return False
    try:
        principal = authenticate(context.store, bearer_token(headers.get("authorization")),
                                 context.settings_token_hash)
        current = context.publisher.current() if principal.allows(Role.READER) else None
    except (AuthError, StoreError):
        return False
    if current is None:
        return False
    await document_response(current, fmt, headers.get("if-none-match"))(scope, receive, send)
    return True


@router.get("/history")
def history(_: ReaderDep, store: StoreDep) -> Page[VersionOut]:
    current = store.current()
    return Page.of([VersionOut.of(record, current) for record in reversed(store.versions())])


@router.get("/diff", responses=problem_responses(404))
def diff(a: VersionQuery, b: VersionQuery, _: ReaderDep,
         publisher: PublisherDep) -> DiffOut:
    return DiffOut.of(diff_documents(publisher.load(a), publisher.load(b)))


@router.get("/{version}", response_class=Response, responses=DOCUMENT_RESPONSES)
def version_extrinsics(
    version: RowId,
    _: ReaderDep,
    publisher: PublisherDep,
    format: Format = "json",
    if_none_match: Annotated[str | None, Header()] = None,
) -> Response:
    return document_response(publisher.load(version), format, if_none_match)


@router.post("/{version}/activate", responses={**WRITE_ERRORS, **problem_responses(404, 409)})
def activate(version: RowId, principal: OperatorDep, publisher: PublisherDep) -> Activated:
    reason = f"activated by token {principal.token_id}"
    publisher.activate(version, reason)
    return Activated(version=version, reason=reason)

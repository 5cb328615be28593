"""``Annotated[..., Depends()]`` aliases, so routes read like domain code.

Authentication runs on every ``/api`` route but ``GET /api/health``: the bearer token names a
principal, each route alias demands a role. State-changing requests pass the Host and Origin checks
first, in the same dependency (the one place requests are refused before a route runs). All of
these are ``async`` and trivial, so no request pays a thread hop for them.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import Principal, authenticate, bearer_token, check_request_origin, require
from service.capture_desk import CaptureDesk
from service.context import ServiceContext
from service.publishing import Publisher
from service.store import Role, Store

_bearer = HTTPBearer(auto_error=False, description="a token from `booth token create --role ...`")


async def get_context(request: Request) -> ServiceContext:
    return request.app.state.context


ContextDep = Annotated[ServiceContext, Depends(get_context)]


async def get_store(context: ContextDep) -> Store:
    return context.store


async def get_publisher(context: ContextDep) -> Publisher:
    return context.publisher


async def get_desk(context: ContextDep) -> CaptureDesk:
    return context.desk


StoreDep = Annotated[Store, Depends(get_store)]
PublisherDep = Annotated[Publisher, Depends(get_publisher)]
DeskDep = Annotated[CaptureDesk, Depends(get_desk)]


async def get_principal(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    """The caller, after the Host and Origin checks of a state-changing request."""
    context: ServiceContext = request.app.state.context  # not a sub-dependency: this runs on every request
    settings = context.settings
    check_request_origin(request.method, request.headers, request.url.scheme, settings.accepted_hosts(),
                         settings.cors_origins)
    header = request.headers.get("authorization") if credentials is None else f"Bearer {credentials.credentials}"
    return authenticate(context.store, bearer_token(header), context.settings_token_hash)


PrincipalDep = Annotated[Principal, Depends(get_principal)]


async def reader(principal: PrincipalDep) -> Principal:
    return require(principal, Role.READER)


async def operator(principal: PrincipalDep) -> Principal:
    return require(principal, Role.OPERATOR)


async def admin(principal: PrincipalDep) -> Principal:
    return require(principal, Role.ADMIN)


ReaderDep = Annotated[Principal, Depends(reader)]
OperatorDep = Annotated[Principal, Depends(operator)]
AdminDep = Annotated[Principal, Depends(admin)]

"""Tokens (admin): list, create (shown once), revoke; ``whoami`` for any token."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from service.auth import create_token
from service.deps import AdminDep, PrincipalDep, StoreDep
from service.schemas import (
    READ_ERRORS,
    WRITE_ERRORS,
    Page,
    TokenCreate,
    TokenCreated,
    TokenOut,
    WhoAmI,
    problem_responses,
)

router = APIRouter(prefix="/api", tags=["tokens"], responses=READ_ERRORS)


@router.get("/whoami")
async def whoami(principal: PrincipalDep) -> WhoAmI:
    return WhoAmI.of(principal)


@router.get("/tokens")
def list_tokens(_: AdminDep, store: StoreDep) -> Page[TokenOut]:
    return Page.of([TokenOut.of(record) for record in store.tokens()])


@router.post("/tokens", status_code=status.HTTP_201_CREATED, responses=WRITE_ERRORS)
def new_token(body: TokenCreate, _: AdminDep, store: StoreDep) -> TokenCreated:
    token_id, token = create_token(store, body.role, body.name)
    return TokenCreated(id=token_id, role=body.role, token=token)


@router.delete("/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses={**WRITE_ERRORS, **problem_responses(404)})
def revoke_token(token_id: str, _: AdminDep, store: StoreDep) -> Response:
    store.revoke_token(token_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)

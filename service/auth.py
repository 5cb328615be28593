"""Bearer tokens with roles, stored hashed and compared in constant time; Host and Origin checks.

A token reads ``booth_<id>_<secret>``: ``id`` finds the row, the SHA-256 of the whole token is
compared with the stored hash by ``hmac.compare_digest``. The secret has 256 bits of entropy, so a
plain (unsalted, fast) hash is enough: nobody can guess it, offline or not. Roles are ordered:
reader (GET extrinsics and reports) < operator (cameras, sessions, captures, calibrate, jobs,
activate, events, nightly) < admin (tokens).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from urllib.parse import urlsplit

from service.store import Role, ServiceError, Store

TOKEN_PREFIX = "booth"
TOKEN_ID_BYTES = 6  # 12 hex characters: finds the row, not secret
TOKEN_SECRET_BYTES = 32  # 256 bits of entropy
SETTINGS_TOKEN_ID = "settings"  # the principal of the bootstrap token from the settings
ROLE_RANK = {Role.READER: 0, Role.OPERATOR: 1, Role.ADMIN: 2}
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class AuthError(ServiceError):
    """Base of the errors that refuse a request before it reaches a route."""


class AuthenticationError(AuthError):
    """Raised when a request has no bearer token, a malformed one, or one that is unknown or revoked."""


class PermissionDeniedError(AuthError):
    """Raised when the token's role is below the role the route needs."""


class BadHostError(AuthError):
    """Raised when a state-changing request names a Host this service does not answer to."""


class CrossOriginError(AuthError):
    """Raised when a state-changing request comes from a browser page of another origin."""


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: the token's id and role."""

    token_id: str
    role: Role

    def allows(self, role: Role) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def token_hash(token: str) -> str:
    """SHA-256 (hex) of a token: what the store keeps."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token() -> tuple[str, str]:
    """A fresh ``(token id, token)``."""
    token_id = secrets.token_hex(TOKEN_ID_BYTES)
    return token_id, f"{TOKEN_PREFIX}_{token_id}_{secrets.token_urlsafe(TOKEN_SECRET_BYTES)}"


def create_token(store: Store, role: Role, name: str = "") -> tuple[str, str]:
    """Store a new token's hash with ``role``; returns ``(token id, token)`` (the only time it is seen)."""
    token_id, token = new_token()
    store.add_token(token_id, Role(role), token_hash(token), name)
    return token_id, token


def _token_id(token: str) -> str | None:
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != TOKEN_PREFIX or len(parts[1]) != 2 * TOKEN_ID_BYTES:
        return None
    return parts[1]


def bearer_token(authorization: str | None) -> str:
    """The token of an ``Authorization: Bearer <token>`` header."""
    if not authorization:
        raise AuthenticationError("this route needs an Authorization: Bearer <token> header")
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthenticationError("the Authorization header must read: Bearer <token>")
    return token.strip()


def authenticate(store: Store, token: str, settings_token_hash: str | None = None) -> Principal:
    """The principal of a presented token; AuthenticationError if unknown, revoked or wrong."""
    presented = token_hash(token)
    if settings_token_hash is not None and hmac.compare_digest(presented, settings_token_hash):
        return Principal(SETTINGS_TOKEN_ID, Role.ADMIN)
    token_id = _token_id(token)
    record = store.find_token(token_id) if token_id else None
    # compare against a dummy hash when the id is unknown, so timing says nothing about ids either
    expected = record.hash if record is not None else token_hash("")
    if not hmac.compare_digest(presented, expected) or record is None:
        raise AuthenticationError("the token is unknown or revoked")
    return Principal(record.id, record.role)


def require(principal: Principal, role: Role) -> Principal:
    """``principal`` if its role is at least ``role``, else PermissionDeniedError."""
    if not principal.allows(role):
        raise PermissionDeniedError(f"this route needs the {role} role; the token has {principal.role}")
    return principal


def _host_name(host_header: str) -> str:
    try:
        return (urlsplit(f"//{host_header}").hostname or "").lower()
    except ValueError:
        return ""


def check_request_origin(method: str, headers: Mapping[str, str], scheme: str, accepted_hosts: Collection[str],
                         allowed_origins: Collection[str]) -> None:
    """Refuse a state-changing request whose Host is not ours (DNS rebinding) or whose Origin is foreign.

    Requests without an Origin header (scripts, curl) pass the origin check; browsers always send
    one with a cross-origin POST. The page served by this service has the same origin as the Host.
    """
    if method.upper() in SAFE_METHODS:
        return
    host_header = headers.get("host", "")
    host = _host_name(host_header)
    if "*" not in accepted_hosts and host not in accepted_hosts:
        raise BadHostError(f"Host {host_header!r} is not one this service answers to (setting allowed_hosts)")
    origin = headers.get("origin")
    if origin is None:
        return
    same_origin = f"{scheme}://{host_header}".lower()
    if origin.lower() != same_origin and origin not in allowed_origins:
        raise CrossOriginError(f"Origin {origin!r} may not change state here (setting cors_origins)")

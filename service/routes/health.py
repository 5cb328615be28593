"""``GET /api/health``: the one route without a token (liveness for monitors)."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import ContextDep
from service.schemas import Health

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health")
async def health(context: ContextDep) -> Health:
    current = context.store.current()
    return Health(current_version=current.version if current else None, booth=context.backend.name)

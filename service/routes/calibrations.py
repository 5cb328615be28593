"""Calibration reports: what a version was made from, what was left out and why, the gate's verdict."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.deps import PublisherDep, ReaderDep

router = APIRouter(prefix="/api/calibrations", tags=["calibrations"])


@router.get("/{version}/report")
def report(version: int, _: ReaderDep, publisher: PublisherDep) -> dict[str, Any]:
    return publisher.report(version)

"""Calibration reports: what a version was made from, what was left out and why, the gate's verdict;
and the result view's data: point-to-model distance histograms per camera and the merged cloud."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Response, status

from service.deps import PublisherDep, ReaderDep
from service.publishing import CLOUD_VIEW, RESIDUALS_VIEW, StoredView
from service.routes.extrinsics import etag_matches
from service.routes.params import RowId
from service.schemas import READ_ERRORS, CloudOut, ResidualsOut, problem_responses

router = APIRouter(prefix="/api/calibrations", tags=["calibrations"],
                   responses={**READ_ERRORS, **problem_responses(404)})
# A version's data never change, so a strong ETag names them; like the extrinsics, clients may keep
# the histograms but revalidate (cheap: 304).
RESIDUALS_CACHE_CONTROL = {"Cache-Control": "no-cache"}
# The cloud is what the cameras saw inside the scan booth (only cube points for now, scene points
# may follow): private like the camera previews and captures, so never stored by any cache.
CLOUD_CACHE_CONTROL = {"Cache-Control": "no-store", "Pragma": "no-cache"}
NOT_MODIFIED = {304: {"description": "If-None-Match names the current ETag"}}


def view_response(view: StoredView, headers: dict[str, str], if_none_match: str | None) -> Response:
    """A stored view as it was stored (checked against its model when it was made), with its ETag;
    304 when If-None-Match names it."""
    headers = {"ETag": view.etag, **headers}
    if etag_matches(if_none_match, view.etag):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return Response(view.text, media_type="application/json", headers=headers)


@router.get("/{version}/report")
def report(version: RowId, _: ReaderDep, publisher: PublisherDep) -> dict[str, Any]:
    return publisher.report(version)


@router.get("/{version}/residuals", response_model=ResidualsOut, responses=NOT_MODIFIED)
def residuals(version: RowId, _: ReaderDep, publisher: PublisherDep,
              if_none_match: Annotated[str | None, Header()] = None) -> Response:
    return view_response(publisher.view(version, RESIDUALS_VIEW), RESIDUALS_CACHE_CONTROL, if_none_match)


@router.get("/{version}/cloud", response_model=CloudOut, responses=NOT_MODIFIED)
def cloud(version: RowId, _: ReaderDep, publisher: PublisherDep,
          if_none_match: Annotated[str | None, Header()] = None) -> Response:
    return view_response(publisher.view(version, CLOUD_VIEW), CLOUD_CACHE_CONTROL, if_none_match)

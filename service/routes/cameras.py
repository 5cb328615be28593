"""Cameras: the list with status, and a private, uncached preview per camera."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.deps import ContextDep, DeskDep, OperatorDep
from service.schemas import READ_ERRORS, CameraOut, Page, problem_responses

router = APIRouter(prefix="/api/cameras", tags=["cameras"], responses=READ_ERRORS)
NO_STORE = {"Cache-Control": "no-store", "Pragma": "no-cache"}  # previews are private: never cached


@router.get("")
def list_cameras(_: OperatorDep, context: ContextDep) -> Page[CameraOut]:
    booth = context.backend.booth
    cameras = []
    for serial, health in context.backend.health().items():
        row, col = booth.position_of(serial) if serial in booth.serials else (None, None)
        cameras.append(CameraOut(serial=serial, row=row, col=col, state=str(health.state), connected=health.connected,
                                 last_frame_time_s=health.last_frame_time_s, dropped_frames=health.dropped_frames,
                                 temperature_c=health.temperature_c, detail=health.detail, action=health.action))
    return Page.of(cameras)


PREVIEW_RESPONSES = {
    **problem_responses(404),
    200: {"content": {"image/jpeg": {}},
          "description": "the camera's newest frame, colour with the cube region drawn; X-Three-Faces: whether the "
                         "newest cube check of this camera saw 3 faces"},
    503: {"description": "the live booth's camera process is restarting, or the camera has no colour stream"},
}


@router.get("/{serial}/preview", response_class=Response, responses=PREVIEW_RESPONSES)
def preview(serial: str, _: OperatorDep, desk: DeskDep) -> Response:
    shot = desk.preview(serial)
    headers = {**NO_STORE, "X-Cube-Seen": str(shot.cube_seen).lower(), "X-Three-Faces": str(shot.three_faces).lower(),
               "X-Preview-Note": shot.note.encode("ascii", "replace").decode()[:200]}
    return Response(shot.jpeg, media_type="image/jpeg", headers=headers)

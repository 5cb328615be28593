"""Downloads for reconstruction software and for checking a calibration by eye: a version's Open3D
export (reader: calibration data), and the scan of one capture of the version's session fused with
it (operator: it shows the inside of the booth, like the previews, so it is never cached)."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Response

from calibration.errors import CalibrationError
from cameras.errors import CameraError
from cameras.recording_set import open_recording_set
from service.deps import ContextDep, OperatorDep, PublisherDep, ReaderDep, StoreDep
from service.exports import open3d_zip, ply_bytes
from service.extrinsics_document import REFERENCE_FRAME
from service.fusion import capture_files, cloud_of, fuse_capture
from service.routes.params import RowId
from service.schemas import READ_ERRORS, problem_responses
from service.store import NotFoundError

router = APIRouter(tags=["exports"], responses={**READ_ERRORS, **problem_responses(404)})
SCAN_VOXEL_M = 0.004  # the download is thinned to one point per 4 mm voxel: a few hundred thousand points
# a version never changes: clients may keep its export but revalidate; a scan is private: never stored
EXPORT_HEADERS = {"Cache-Control": "no-cache"}
SCAN_HEADERS = {"Cache-Control": "no-store", "Pragma": "no-cache"}
POSITION_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"


@router.get("/api/extrinsics/{version}/open3d", response_class=Response,
            responses={200: {"content": {"application/zip": {}},
                             "description": "Open3D camera parameters, trajectories and depth-correction maps"}})
def open3d_export(version: RowId, _: ReaderDep, publisher: PublisherDep) -> Response:
    document = publisher.load(version).document
    name = f"booth-v{version}-open3d"
    try:
        data = open3d_zip(document, document.transforms(), REFERENCE_FRAME, name)
    except CalibrationError as error:  # a version stored before documents carried intrinsics
        raise NotFoundError(f"version {version} has no Open3D export: {error}") from error
    return Response(data, media_type="application/zip",
                    headers={**EXPORT_HEADERS, "Content-Disposition": f'attachment; filename="{name}.zip"'})


@router.get("/api/calibrations/{version}/scan.ply", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "binary PLY: one capture of every camera fused with this version"}})
def scan(version: RowId, _: OperatorDep, publisher: PublisherDep, store: StoreDep, context: ContextDep,
         position: Annotated[str | None, Query(pattern=POSITION_PATTERN, max_length=64)] = None) -> Response:
    published = publisher.load(version)
    if published.record.session_id is None:
        raise NotFoundError(f"version {version} was not calibrated from a session of this service")
    folder = context.settings.sessions_dir / store.session(published.record.session_id).folder
    try:
        chosen = position or next(iter(open_recording_set(folder).positions))
        files = capture_files(folder, chosen)
        fused = fuse_capture(files, published.document, published.document.transforms(), context.settings.workers)
    except (CalibrationError, CameraError) as error:
        raise NotFoundError(f"version {version}: no scan of its session: {error}") from error
    cloud = cloud_of(fused, SCAN_VOXEL_M)
    data = ply_bytes(np.asarray(cloud.points), np.asarray(cloud.colors))
    filename = f"booth-v{version}-{chosen}.ply"
    return Response(data, media_type="application/octet-stream",
                    headers={**SCAN_HEADERS, "Content-Disposition": f'attachment; filename="{filename}"'})

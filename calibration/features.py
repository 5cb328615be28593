"""One observation end to end (paper, sections 3.3-3.4): a burst of RGB-D frames -> a cube pose.

median depth over the burst -> segmentation -> point cloud with normals -> faces -> cube model,
then the scene's large planes (floor, walls) outside the cube, which the global solve also uses.
A camera that sees only one or two of the cube's faces (level with it, or partly hidden) gives a
partial observation (``CubeObservation.complete`` is False), which the calibration uses where
other cameras fix the cube.
Bad data is an outcome, not an error: every way the cube can be missing or unusable ends in a
:class:`RejectedObservation` whose reason an operator can act on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from calibration.cube_fit import CubeFitParams, fit_cube_report
from calibration.errors import CalibrationError
from calibration.faces import FaceExtraction, FaceExtractionParams, extract_faces
from calibration.observation import CUBE_EDGE_M, CubeObservation, RejectedObservation
from calibration.point_cloud import CubeCloud, PointCloudParams, cube_point_cloud, median_depth
from calibration.rgbd import RGBDFrame
from calibration.scene_planes import ScenePlaneParams, find_scene_planes
from calibration.segmentation import CubeMask, SegmentationParams, segment_cube
from calibration.stopwatch import Stopwatch

UNKNOWN_SERIAL = ""  # the serial of an observation made from no frames at all
DEPTH_EDGE_PX = 1  # segmentation also drops the pixel on each depth discontinuity, the cube's silhouette
PLANES_STREAM = 1  # second random stream of an observation's seed: plane sampling apart from face clustering
# The depth focal length (px) the pixel-count thresholds are stated for: a D415 at 848x480 (65 deg).
# A cube covers (focal x edge / distance)^2 pixels, so on another camera or resolution the same
# distance and visibility mean this ratio squared as many: a D435 at 848x480 (87 deg, 447 px) 0.45x,
# any camera at 424x240 a quarter.
REFERENCE_FOCAL_PX = 665.6


@dataclass(frozen=True, slots=True)
class FeatureParams:
    """Every threshold of per-observation feature extraction, stage by stage."""

    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    cloud: PointCloudParams = field(default_factory=PointCloudParams)
    faces: FaceExtractionParams = field(default_factory=FaceExtractionParams)
    cube: CubeFitParams = field(default_factory=CubeFitParams)
    planes: ScenePlaneParams = field(default_factory=ScenePlaneParams)


@dataclass(frozen=True, slots=True, eq=False)
class ObservationDiagnostics:
    """An observation with what each stage saw, for previews and tuning.

    ``mask`` the segmentation (depth pixels), ``cloud`` the cube points with normals, ``faces`` the
    extracted planes, each None if the pipeline stopped earlier; ``outliers_removed`` face points
    the cube model rejected; ``timings_s`` seconds per stage ("median", "segment", "cloud",
    "faces", "cube", "planes"), empty unless a clock was given.
    """

    result: CubeObservation | RejectedObservation
    mask: CubeMask | None = None
    cloud: CubeCloud | None = None
    faces: FaceExtraction | None = None
    outliers_removed: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)


def _check_burst(frames: Sequence[RGBDFrame]) -> str | None:
    """Why a burst cannot be used, or None."""
    if not frames:
        return "no frames"
    serials = sorted({frame.serial for frame in frames})
    if len(serials) > 1:
        return f"frames from different cameras ({', '.join(serials)})"
    return None


def _color_frame(frames: Sequence[RGBDFrame]) -> RGBDFrame:
    """The frame whose colour makes the mask: any one will do, the middle is nearest the median in time."""
    with_color = [frame for frame in frames if frame.color_rgb is not None] or list(frames)
    return with_color[len(with_color) // 2]


def for_focal_length(params: FeatureParams, focal_px: float) -> FeatureParams:
    """``params`` with every pixel- or point-count threshold scaled from ``REFERENCE_FOCAL_PX`` to a
    depth camera of ``focal_px`` (geometric mean of fx and fy, pixels): the thresholds stand for a
    distance and a visibility (a cube too far away, mostly hidden, a face seen edge-on), not for a
    pixel count of one camera model."""
    area = (focal_px / REFERENCE_FOCAL_PX) ** 2

    def scaled(count: int) -> int:
        return max(1, round(count * area))

    segmentation, cube, faces = params.segmentation, params.cube, params.faces
    return dataclasses.replace(
        params,
        segmentation=dataclasses.replace(segmentation, min_blob_px=scaled(segmentation.min_blob_px),
                                         min_part_px=scaled(segmentation.min_part_px)),
        cube=dataclasses.replace(cube, min_points=scaled(cube.min_points), min_face_points=scaled(cube.min_face_points),
                                 quality_face_points=scaled(cube.quality_face_points)),
        faces=dataclasses.replace(faces, min_cluster_points=scaled(faces.min_cluster_points)),
    )


def _cube_params(params: FeatureParams) -> CubeFitParams:
    """The cube fit's parameters with the outline inset the segmentation leaves (its erosion and
    the silhouette's depth-edge pixel), which a partial view's centre along its edge depends on."""
    inset = params.segmentation.border_erosion_px + DEPTH_EDGE_PX
    return dataclasses.replace(params.cube, outline_inset_px=float(inset))


def observe_cube_with_diagnostics(
    frames: Sequence[RGBDFrame],
    position: str,
    edge_m: float = CUBE_EDGE_M,
    depth_scale_factor: float = 1.0,
    params: FeatureParams | None = None,
    seed: int = 0,
    clock: Callable[[], float] | None = None,
) -> ObservationDiagnostics:
    """:func:`observe_cube` keeping every stage's output; ``clock`` (e.g. ``time.perf_counter``,
    seconds) turns on stage timings."""
    params = params or FeatureParams()
    serial = frames[0].serial if frames else UNKNOWN_SERIAL
    watch = Stopwatch(clock)

    def reject(reason: str, mask: CubeMask | None = None, cloud: CubeCloud | None = None) -> ObservationDiagnostics:
        return ObservationDiagnostics(
            RejectedObservation(serial, position, reason), mask, cloud, timings_s=watch.timings_s
        )

    problem = _check_burst(frames)
    if problem is not None:
        return reject(problem)
    try:
        focal_px = float(np.sqrt(frames[0].depth_intrinsics.fx * frames[0].depth_intrinsics.fy))
        params = for_focal_length(params, focal_px)
        depth_raw = median_depth(frames, params.cloud.median_min_valid_fraction)
        frame = dataclasses.replace(_color_frame(frames), depth_raw=depth_raw)
        watch.lap("median")
        mask = segment_cube(frame, params.segmentation, edge_m)
        watch.lap("segment")
        if not mask.found:
            return reject(str(mask.reason), mask=mask)
        cloud = cube_point_cloud(frame, mask.mask, depth_scale_factor, params.cloud)
        watch.lap("cloud")
        if len(cloud) < params.cube.min_points:
            return reject(f"too few cube points ({len(cloud)} < {params.cube.min_points})", mask=mask, cloud=cloud)
        faces = extract_faces(cloud.points, cloud.normals, params.faces, np.random.default_rng(seed))
        watch.lap("faces")
        report = fit_cube_report(faces, serial, position, edge_m, _cube_params(params), focal_px)
        watch.lap("cube")
        result = report.result
        if isinstance(result, CubeObservation):
            planes = find_scene_planes(
                frame.depth_m * depth_scale_factor,
                frame.depth_intrinsics,
                mask.mask,
                params.planes,
                np.random.default_rng([seed, PLANES_STREAM]),
            )
            result = dataclasses.replace(result, scene_planes=planes)
            watch.lap("planes")
    except CalibrationError as error:  # malformed frames (shapes that contradict their intrinsics, ...)
        return reject(str(error))
    return ObservationDiagnostics(result, mask, cloud, faces, report.outliers_removed, watch.timings_s)


def observe_cube(
    frames: Sequence[RGBDFrame],
    position: str,
    edge_m: float = CUBE_EDGE_M,
    depth_scale_factor: float = 1.0,
    params: FeatureParams | None = None,
    seed: int = 0,
) -> CubeObservation | RejectedObservation:
    """The cube as one camera saw it in a burst of frames at one position.

    ``frames``: a burst of RGB-D frames from one camera (depth (H, W) uint16, colour (h, w, 3)
    uint8, any resolutions); ``edge_m`` the cube's edge in metres; ``depth_scale_factor``
    multiplies every depth (per-camera scale correction); ``seed`` seeds the face clustering.
    Returns a :class:`CubeObservation` in the depth sensor's frame (with the scene's large planes
    outside the cube, see ``calibration.scene_planes``), or a
    :class:`RejectedObservation` naming the reason (no colour stream, no cube, too few points,
    faces missing or not orthogonal, residual too large, malformed frames). Never raises for bad
    data.
    """
    return observe_cube_with_diagnostics(frames, position, edge_m, depth_scale_factor, params, seed).result

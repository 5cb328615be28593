"""``booth fuse``: one capture of every camera merged into one coloured cloud (or a TSDF mesh) with a
calibration applied: the picture a user checks a calibration by, and a scan of whatever stood in the
booth (a person, a mannequin, the cube).

Per camera, from its recording of the capture:

1. the burst's depth frames are merged per pixel by their median (a pixel must be valid in at least
   half of them): stereo noise is independent from frame to frame, holes and flying pixels flicker;
2. flying pixels are dropped: at a depth discontinuity the stereo matcher mixes the near and the
   far surface and reports points in between that lie on neither, so a pixel whose 3 x 3
   neighbourhood spans more than ``FLYING_PIXEL_JUMP`` of its depth is left out;
3. depth is corrected exactly as the calibration measured it: recorded units x depth units x the
   camera's depth-correction map (``service.exports.depth_correction_map``: ``depth_scale`` times
   the smooth field), then lifted with the recording's own depth intrinsics;
4. each point is coloured from the colour frame through the recording's depth-to-colour extrinsic
   and colour intrinsics (distortion included); a point the colour sensor cannot see (outside its
   image, or behind a nearer surface from its viewpoint) is grey;
5. the points go into the document's frame with the camera's pose.

The mesh integrates each camera's corrected depth, with its colour registered onto the depth pixels
as above, into Open3D's scalable TSDF (a VoxelBlockGrid; depth intrinsics, extrinsic =
camera-from-world).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from calibration.camera_model import Distortion, Intrinsics, deproject, project
from calibration.errors import CalibrationError
from calibration.rgbd import INVALID_DEPTH_RAW
from calibration.transforms import apply_transform, invert_transform
from cameras.errors import RecordingError
from cameras.playback import RECORDING_SUFFIXES, read_recordings
from cameras.recording import Recording
from cameras.recording_set import open_recording_set
from service.exports import depth_correction_map, write_atomically
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument

FLYING_PIXEL_JUMP = 0.03  # relative depth range in a 3 x 3 window above which a pixel mixes two surfaces
MIN_VALID_SHARE = 0.5  # a pixel must be valid in at least this share of the burst's frames
OCCLUSION_MARGIN = 0.02  # relative: a point this much behind the colour sensor's nearest surface is hidden from it
UNSEEN_GREY = 0.5  # colour (0-1) of points the colour sensor does not see
DEFAULT_MESH_VOXEL_M = 0.008  # the whole booth (walls, floor) at 8 mm: about 2 million triangles
SDF_TRUNCATION_VOXELS = 5.0  # TSDF truncation distance in voxels: a few times the depth noise at 1-2 m
TSDF_BLOCK_VOXELS = 16  # voxels along a hashed block's edge
TSDF_INITIAL_BLOCKS = 50_000  # the block hash map's first capacity (it grows as needed)
MIN_TSDF_WEIGHT = 0.5  # one camera's one observation is enough for a surface: each camera integrates once
MAX_DEPTH_M = 10.0  # depth beyond this is not integrated (D4xx range; the booth is 2-3 m across)


class FusionError(CalibrationError):
    """Raised when a capture cannot be fused: no recordings, no camera of the document, a bad folder."""


@dataclass(frozen=True, slots=True, eq=False)
class CameraScan:
    """One camera's part of a fused capture: its corrected depth image (H, W) metres (0 = none),
    the colour (H, W, 3) float 0-1 registered onto its depth pixels, and its points (N, 3) in the
    document's frame with their colours (N, 3) and depth pixels (N, 2) (column, row)."""

    serial: str
    depth_m: np.ndarray
    color_on_depth: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    intrinsics: Intrinsics
    frame_from_camera: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class FusedCapture:
    """Every camera's scan of one capture; ``skipped``: the cameras left out, with the reason."""

    scans: tuple[CameraScan, ...]
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def points(self) -> np.ndarray:
        return np.concatenate([scan.points for scan in self.scans]) if self.scans else np.empty((0, 3))

    @property
    def colors(self) -> np.ndarray:
        return np.concatenate([scan.colors for scan in self.scans]) if self.scans else np.empty((0, 3))


def capture_files(folder: Path, position: str | None = None) -> dict[str, Path]:
    """The recordings of one capture, per serial: ``folder`` is a position folder (``<serial>.bag``
    or ``.db3`` files) or a recording set / session (``booth.toml``), of which ``position`` names
    one; without it a set must hold exactly one position. ``FusionError`` naming the folder else."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FusionError(f"{folder}: not a folder")
    if (folder / "booth.toml").is_file():
        positions = open_recording_set(folder).positions
        if position is None and len(positions) == 1:
            position = next(iter(positions))
        if position not in positions:
            wanted = "name one with --position" if position is None else f"it has no position {position!r}"
            raise FusionError(f"{folder}: a recording set of {len(positions)} positions ({', '.join(positions)}): "
                              f"{wanted}")
        return dict(positions[position])
    if position is not None:
        raise FusionError(f"{folder}: --position needs a recording set (a folder with booth.toml)")
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix in RECORDING_SUFFIXES and not path.name.startswith("."):
            if path.stem in files:
                raise FusionError(f"{folder}: camera {path.stem} has both {files[path.stem].name} and {path.name}")
            files[path.stem] = path
    if not files:
        raise FusionError(f"{folder}: no .bag or .db3 recordings (a position folder or a recording set is expected)")
    return files


def merged_depth_raw(frames: Sequence[np.ndarray]) -> np.ndarray:
    """The per-pixel median (H, W) float64 of a burst's z16 frames over the frames where the pixel
    is valid, 0 where it is valid in fewer than ``MIN_VALID_SHARE`` of them."""
    stack = np.stack(frames).astype(np.float64)
    valid = (stack > 0) & (stack != INVALID_DEPTH_RAW)
    stack[~valid] = np.nan
    enough = valid.sum(axis=0) >= max(1, int(np.ceil(MIN_VALID_SHARE * len(frames))))
    merged = np.zeros(stack.shape[1:])
    merged[enough] = np.nanmedian(stack[:, enough], axis=0)
    return merged


def flying_pixels(depth_m: np.ndarray) -> np.ndarray:
    """Pixels (H, W) bool whose valid 3 x 3 neighbourhood spans more than ``FLYING_PIXEL_JUMP`` of their depth."""
    valid = depth_m > 0
    kernel = np.ones((3, 3), np.uint8)
    highest = cv2.dilate(np.where(valid, depth_m, 0.0).astype(np.float32), kernel)
    lowest = cv2.erode(np.where(valid, depth_m, np.inf).astype(np.float32), kernel)
    return valid & ((highest - lowest) > FLYING_PIXEL_JUMP * depth_m)


def _colors_seen(recording: Recording, points_depth: np.ndarray, color_rgb: np.ndarray | None) -> np.ndarray:
    """Colours (N, 3) 0-1 of depth-frame points (N, 3) from the colour image, grey where unseen."""
    colors = np.full((len(points_depth), 3), UNSEEN_GREY)
    intrinsics = recording.color_intrinsics
    if color_rgb is None or intrinsics is None or not len(points_depth):
        return colors
    points_color = apply_transform(recording.color_from_depth, points_depth)
    pixels = np.rint(project(intrinsics, points_color))
    inside = np.isfinite(pixels).all(axis=1)
    inside[inside] = ((pixels[inside] >= 0) & (pixels[inside] < [intrinsics.width, intrinsics.height])).all(axis=1)
    index = np.flatnonzero(inside)
    flat = (pixels[index, 1] * intrinsics.width + pixels[index, 0]).astype(np.int64)
    # the colour sensor sees the nearest surface along each of its pixels: points behind it are hidden
    nearest = np.full(intrinsics.width * intrinsics.height, np.inf)
    np.minimum.at(nearest, flat, points_color[index, 2])
    seen = points_color[index, 2] <= nearest[flat] * (1 + OCCLUSION_MARGIN)
    colors[index[seen]] = color_rgb.reshape(-1, 3)[flat[seen]] / 255.0
    return colors


def scan_camera(recording: Recording, camera: CameraExtrinsics, frame_from_camera: np.ndarray) -> CameraScan:
    """One camera's scan of a capture (see the module docstring), in the frame ``frame_from_camera`` maps to."""
    intrinsics = recording.depth_intrinsics
    frames = recording.frames()
    raw = merged_depth_raw([frame.depth_raw for frame in frames])
    depth_m = raw * recording.depth_scale * depth_correction_map(camera, intrinsics)
    depth_m[flying_pixels(depth_m)] = 0.0
    rows, cols = np.nonzero(depth_m > 0)
    pixels = np.column_stack([cols, rows]).astype(np.float64)
    points_depth = deproject(intrinsics, pixels, depth_m[rows, cols])
    colors = _colors_seen(recording, points_depth, frames[len(frames) // 2].color_rgb)
    color_on_depth = np.full((intrinsics.height, intrinsics.width, 3), UNSEEN_GREY)
    color_on_depth[rows, cols] = colors
    return CameraScan(recording.serial, depth_m, color_on_depth, apply_transform(frame_from_camera, points_depth),
                      colors, pixels, intrinsics, frame_from_camera)


def fuse_recordings(recordings: Mapping[str, Recording], document: ExtrinsicsDocument,
                    poses: Mapping[str, np.ndarray]) -> FusedCapture:
    """Every camera's scan of a capture (``recordings`` per serial); ``poses`` (serial -> (4, 4))
    place each camera in the output frame. Cameras the document did not calibrate are skipped."""
    scans, skipped = [], {}
    for serial, recording in sorted(recordings.items()):
        if serial not in poses:
            skipped[serial] = "not calibrated in the extrinsics document"
            continue
        if recording.serial != serial:
            skipped[serial] = f"its recording was made by camera {recording.serial}"
            continue
        scans.append(scan_camera(recording, document.camera(serial), poses[serial]))
    return FusedCapture(tuple(scans), skipped)


def fuse_capture(files: Mapping[str, Path], document: ExtrinsicsDocument, poses: Mapping[str, np.ndarray],
                 workers: int = 2) -> FusedCapture:
    """Read a capture's recordings (``capture_files``) in worker processes and fuse them; a file that
    cannot be read skips its camera with the reason."""
    read = read_recordings([files[serial] for serial in sorted(files)], workers)
    recordings: dict[str, Recording] = {}
    unreadable: dict[str, str] = {}
    for serial in sorted(files):
        result = read[files[serial]]
        if isinstance(result, RecordingError):
            unreadable[serial] = str(result)
        else:
            recordings[serial] = result
    fused = fuse_recordings(recordings, document, poses)
    if not fused.scans:
        reasons = "; ".join(f"{s}: {r}" for s, r in {**unreadable, **fused.skipped}.items())
        raise FusionError(f"no camera of the capture could be fused ({reasons})")
    return FusedCapture(fused.scans, {**unreadable, **fused.skipped})


def cloud_of(fused: FusedCapture, voxel_m: float = 0.0) -> o3d.geometry.PointCloud:
    """The fused points as an Open3D cloud with their colours, thinned to one point per ``voxel_m``
    voxel when it is > 0."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused.points))
    cloud.colors = o3d.utility.Vector3dVector(fused.colors)
    return cloud.voxel_down_sample(voxel_m) if voxel_m > 0 else cloud


def mesh_of(fused: FusedCapture, voxel_m: float = DEFAULT_MESH_VOXEL_M) -> tuple[o3d.geometry.TriangleMesh, list[str]]:
    """A TSDF mesh of the fused capture (voxel ``voxel_m`` metres) and warnings for the user (a
    depth stream with lens distortion, which Open3D's pinhole model cannot take).

    Open3D's VoxelBlockGrid (the hashed, scalable TSDF of its current API; the legacy
    ScalableTSDFVolume of open3d 0.20 extracts no surface at all) integrates each camera's corrected
    depth with its colour registered onto the depth pixels, so one intrinsic serves both.
    """
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=(1, 1, 3), voxel_size=voxel_m, block_resolution=TSDF_BLOCK_VOXELS,
        block_count=TSDF_INITIAL_BLOCKS, device=o3c.Device("CPU:0"))
    warnings = []
    for scan in fused.scans:
        intrinsics = scan.intrinsics
        if intrinsics.model is not Distortion.NONE and any(intrinsics.coeffs):
            warnings.append(f"camera {scan.serial}: its depth stream reports {intrinsics.model} distortion, which "
                            "the mesh ignores (Open3D's pinhole model); the point cloud accounts for it")
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(scan.depth_m, dtype=np.float32)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(scan.color_on_depth, dtype=np.float32)))
        camera_matrix = o3c.Tensor(intrinsics.K)
        camera_from_frame = o3c.Tensor(invert_transform(scan.frame_from_camera))
        blocks = grid.compute_unique_block_coordinates(depth, camera_matrix, camera_from_frame, 1.0, MAX_DEPTH_M,
                                                       SDF_TRUNCATION_VOXELS)
        grid.integrate(blocks, depth, color, camera_matrix, camera_matrix, camera_from_frame, 1.0, MAX_DEPTH_M,
                       SDF_TRUNCATION_VOXELS)
    mesh = grid.extract_triangle_mesh(weight_threshold=MIN_TSDF_WEIGHT).to_legacy()
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
    mesh.compute_vertex_normals()
    return mesh, warnings


def write_cloud(path: Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a cloud as binary PLY, atomically."""
    write_atomically(Path(path), lambda temporary: o3d.io.write_point_cloud(str(temporary), cloud, write_ascii=False))


def write_mesh(path: Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write a mesh as binary PLY (vertex colours and normals), atomically."""
    write_atomically(Path(path), lambda temporary: o3d.io.write_triangle_mesh(str(temporary), mesh,
                                                                             write_ascii=False))

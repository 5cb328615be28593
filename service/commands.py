"""The work behind ``booth calibrate``, ``export``, ``fuse`` and ``compare`` (the CLI only parses)."""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from calibration.depth_model import DepthCorrection, correct_observations
from calibration.errors import CalibrationError
from calibration.metrics import ground_truth_errors, hausdorff_distance, wasserstein_distance
from calibration.observation import CubeObservation
from calibration.refinement import RefinementParams
from calibration.transforms import rotation_angle_deg, translation_distance_m
from calibration.uncertainty import UNCHECKED
from cameras.errors import CameraError
from cameras.recording_set import GROUND_TRUTH_FILE, load_ground_truth, open_recording_set
from service.exports import (
    OPEN3D_MANIFEST,
    merged_cube_cloud,
    transforms_in_frame,
    write_open3d_export,
    write_ply,
    write_text_atomically,
)
from service.extrinsics_document import (
    ExtrinsicsDocument,
    document_from_result,
    dump_extrinsics,
    load_extrinsics,
    to_calibmarker,
)
from service.fusion import (
    DEFAULT_MESH_VOXEL_M,
    capture_files,
    cloud_of,
    fuse_capture,
    mesh_of,
    write_cloud,
    write_mesh,
)
from service.pipeline import (
    CalibrationRun,
    booth_feature_params,
    depth_intrinsics,
    extract_observations,
    run_booth_frame,
    run_calibration,
)
from service.progress import ProgressBar
from service.report import write_report

EXIT_OK, EXIT_NOTHING_USABLE = 0, 1
M_TO_MM = 1000.0
COMPARE_POINTS = 2000  # exact optimal transport on this many corresponding points takes about a second


def _print_summary(run: CalibrationRun, out: Path) -> None:
    result = run.result
    booth = run.recordings.booth
    print(f"calibrated {len(result.cameras)} of {len(booth.serials)} cameras ({run.method}); wrote {out}")
    for camera in result.uncalibrated:
        print(f"  not calibrated: {camera.serial} (row {camera.row}, col {camera.col}): {camera.reason}")
    if run.rejected:
        print(f"  {len(run.rejected)} observations rejected by feature extraction (see the report for reasons)")
    total = result.metrics.total
    if total.position_error_mm is not None:
        print(f"  Table 1 total: {total.position_error_mm:.2f} mm, {total.angle_error_deg:.3f} deg")
    if (run.recordings.root / GROUND_TRUTH_FILE).is_file() and result.cameras:
        truth = load_ground_truth(run.recordings.root)
        errors = ground_truth_errors(result.transforms, truth.T_reference_from_camera, result.reference_camera)
        print(f"  against ground truth: worst {errors.max_rotation_deg:.3f} deg / {errors.max_translation_mm:.2f} mm,"
              f" mean {errors.mean_rotation_deg:.3f} deg / {errors.mean_translation_mm:.2f} mm")
    verdicts = Counter(camera.verdict for camera in result.cameras if camera.verdict != UNCHECKED)
    if verdicts:
        print("  verdicts (held-out positions): " + ", ".join(f"{count} {name}" for name, count in verdicts.items()))
    stages = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in run.stage_times_s.items())
    print(f"  time: {stages}")


def calibrate_command(recordings: Path, out: Path, method: str, report: Path | None, workers: int,
                      force: bool, depth_self_calibration: bool = True, frame: str = "reference") -> int:
    """Run a calibration, write the document (atomically) and optionally the report.

    ``depth_self_calibration`` (global method only): estimate a depth field per camera besides
    its scale. ``frame`` "booth" adds the floor-aligned booth frame to the document and the report.
    """
    if out.exists() and not force:
        raise CameraError(f"{out}: already exists; pass --force to replace it")
    refinement = RefinementParams(depth_self_calibration=depth_self_calibration)
    run = run_calibration(recordings, method, workers, progress=lambda stage: ProgressBar(f"{stage:>10}"),
                          refinement_params=refinement, scene_planes=True if frame == "booth" else None)
    source = {"session": str(recordings), "positions": len(run.recordings.positions),
              "recordings": run.recordings.recording_count}
    booth_frame = run_booth_frame(run) if frame == "booth" else None
    document = document_from_result(run.result, source, booth_frame=booth_frame, sensors=run.sensors)
    write_text_atomically(out, dump_extrinsics(document))
    if report is not None:
        truth = load_ground_truth(recordings) if (recordings / GROUND_TRUTH_FILE).is_file() else None
        print(f"report: {write_report(run, report, truth, booth_frame)}")
    _print_summary(run, out)
    calibrated_others = [c for c in run.result.cameras if c.serial != run.result.reference_camera]
    return EXIT_OK if calibrated_others else EXIT_NOTHING_USABLE


def _cube_clouds(recordings: Path, transforms: list[dict[str, np.ndarray]], workers: int,
                 corrections: list[Mapping[str, DepthCorrection]] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Merged cube clouds of a recording set under each calibration (with its depth corrections)."""
    recording_set = open_recording_set(recordings)
    params = booth_feature_params(recording_set.booth)
    outcomes = extract_observations(recording_set, params, workers, ProgressBar("  features"))
    observations = [o.result for o in outcomes if isinstance(o.result, CubeObservation)]
    order = list(recording_set.booth.serials)
    intrinsics = depth_intrinsics(outcomes)
    clouds = []
    for k, camera_poses in enumerate(transforms):
        corrected = correct_observations(observations, corrections[k], intrinsics) if corrections else observations
        clouds.append(merged_cube_cloud(corrected, camera_poses, order))
    return clouds


def document_corrections(document: ExtrinsicsDocument) -> dict[str, DepthCorrection]:
    """The depth corrections a document carries (global method), per serial."""
    return {camera.serial: DepthCorrection.from_dict(camera.depth_correction)
            for camera in document.cameras if camera.depth_correction is not None}


def export_command(extrinsics: Path, fmt: str, out: Path | None, recordings: Path | None, workers: int,
                   frame: str = "reference", force: bool = False) -> int:
    """Export the document as the paper's calibmarker file, as a merged PLY of the cube regions or
    for Open3D (a folder, default ``<document>-open3d`` beside it), in the reference frame or
    (``frame`` "booth") the document's booth frame."""
    document = load_extrinsics(extrinsics)
    transforms = transforms_in_frame(document, frame, extrinsics)
    if fmt == "open3d":
        folder = out or extrinsics.with_name(f"{extrinsics.stem}-open3d")
        try:
            manifest = write_open3d_export(document, transforms, frame, folder, force)
        except CalibrationError as error:
            raise CalibrationError(f"{extrinsics}: {error}") from error
        print(f"wrote {folder}: Open3D camera parameters and depth-correction maps of {len(manifest['cameras'])} "
              f"cameras ({frame} frame; {OPEN3D_MANIFEST} says which file is which)")
        return EXIT_OK
    if fmt == "calibmarker":
        text = to_calibmarker(document, transforms)
        if out is None:
            sys.stdout.write(text)
        else:
            write_text_atomically(out, text)
            print(f"wrote {out}")
        return EXIT_OK
    if out is None or recordings is None:
        raise CameraError("export --format ply needs --recordings DIR and --out FILE.ply")
    points, owners = _cube_clouds(recordings, [transforms], workers, [document_corrections(document)])[0]
    write_ply(out, points, owners)
    print(f"wrote {out}: {len(points)} points from {len(set(owners.tolist()))} cameras")
    return EXIT_OK


def fuse_command(capture: Path, extrinsics: Path, out: Path, mesh: bool = False, position: str | None = None,
                 frame: str = "reference", voxel_mm: float | None = None, workers: int = 2,
                 force: bool = False) -> int:
    """Merge one capture of every camera into a coloured PLY (or, with ``mesh``, a TSDF mesh) with
    the document's poses and depth corrections applied (``service.fusion``)."""
    if out.exists() and not force:
        raise CameraError(f"{out}: already exists; pass --force to replace it")
    document = load_extrinsics(extrinsics)
    poses = transforms_in_frame(document, frame, extrinsics)
    fused = fuse_capture(capture_files(capture, position), document, poses, workers)
    for serial, reason in fused.skipped.items():
        print(f"  left out: camera {serial}: {reason}")
    cameras = f"{len(fused.scans)} cameras ({frame} frame)"
    if mesh:
        triangles, warnings = mesh_of(fused, DEFAULT_MESH_VOXEL_M if voxel_mm is None else voxel_mm / M_TO_MM)
        for warning in warnings:
            print(f"  note: {warning}")
        write_mesh(out, triangles)
        print(f"wrote {out}: a mesh of {len(triangles.triangles)} triangles from {cameras}")
    else:
        cloud = cloud_of(fused, 0.0 if voxel_mm is None else voxel_mm / M_TO_MM)
        write_cloud(out, cloud)
        print(f"wrote {out}: {len(cloud.points)} coloured points from {cameras}")
    return EXIT_OK


def compare_command(a: Path, b: Path, recordings: Path, workers: int) -> int:
    """Per-camera change between two calibrations and the paper's Table 3 distances between their clouds."""
    first, second = load_extrinsics(a), load_extrinsics(b)
    transforms_a, transforms_b = first.transforms(), second.transforms()
    print(f"{'camera':>14} {'change mm':>10} {'change deg':>10}")
    for serial in sorted(set(transforms_a) & set(transforms_b)):
        distance = translation_distance_m(transforms_a[serial], transforms_b[serial]) * M_TO_MM
        angle = rotation_angle_deg(transforms_a[serial], transforms_b[serial])
        print(f"{serial:>14} {distance:10.2f} {angle:10.3f}")
    for serial in sorted(set(transforms_a) ^ set(transforms_b)):
        print(f"{serial:>14} only in {'A' if serial in transforms_a else 'B'}")
    common = set(transforms_a) & set(transforms_b)
    shared = [{s: m for s, m in poses.items() if s in common} for poses in (transforms_a, transforms_b)]
    corrections = [document_corrections(first), document_corrections(second)]
    (cloud_a, _), (cloud_b, _) = _cube_clouds(recordings, shared, workers, corrections)
    if len(cloud_a) == 0 or len(cloud_a) != len(cloud_b):
        raise CameraError(f"{recordings}: the two calibrations do not reconstruct the same cameras' cube points")
    hausdorff = hausdorff_distance(cloud_a, cloud_b) * M_TO_MM
    # both clouds are the same observations under two calibrations: subsampling them with the same
    # indices keeps that correspondence, where independent subsamples would measure sampling noise
    sample = np.random.default_rng(0).choice(len(cloud_a), min(COMPARE_POINTS, len(cloud_a)), replace=False)
    wasserstein = wasserstein_distance(cloud_a[sample], cloud_b[sample], max_points=len(sample)) * M_TO_MM
    print(f"Table 3: Hausdorff {hausdorff:.2f} mm, Wasserstein {wasserstein:.2f} mm "
          f"({len(cloud_a)} and {len(cloud_b)} cube points)")
    return EXIT_OK

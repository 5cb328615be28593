"""The calibration report: Markdown with PNG plots, written by ``booth calibrate --report DIR``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # no pyplot: reports render headless with no global state

from calibration.booth_frame import BoothFrame
from calibration.graph_calibration import PARTIAL_OUTLIER_PREFIX
from calibration.metrics import M_TO_MM, GroundTruthErrors, GroupMetrics, ground_truth_errors
from calibration.refinement import OUTLIER_PREFIX
from calibration.uncertainty import UNCHECKED
from cameras.recording_set import GroundTruth
from service.pipeline import CalibrationRun

REPORT_FILE = "report.md"
POSES_PLOT = "camera_poses.png"
ARROW_LENGTH_M = 0.25  # viewing-direction arrows in the pose plots
PLOT_DPI = 110
PERCENT = 100.0


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _booth_axes(transforms: Mapping[str, np.ndarray], rows: tuple[tuple[str, ...], ...]) -> np.ndarray:
    """Orthonormal (horizontal 1, horizontal 2, up) axes in the reference frame, as rows of a 3x3.

    Up points from the bottom row's cameras to the top row's (row 1 is the top), which holds for
    any mounting; with one row it falls back to the reference camera's -y.
    """
    centres = [np.mean([transforms[s][:3, 3] for s in row if s in transforms], axis=0)
               for row in rows if any(s in transforms for s in row)]
    up = centres[0] - centres[-1] if len(centres) > 1 else np.array([0.0, -1.0, 0.0])
    up /= np.linalg.norm(up)
    forward = np.array([0.0, 0.0, 1.0]) - up * up[2]
    forward /= np.linalg.norm(forward)
    return np.array([forward, np.cross(up, forward), up])


def plot_camera_poses(run: CalibrationRun, path: Path, truth: GroundTruth | None = None) -> None:
    """Top and side views of every calibrated camera (and the ground truth, if known) to ``path``."""
    transforms = run.result.transforms
    axes_matrix = _booth_axes(transforms, run.recordings.booth.rows)
    figure = Figure(figsize=(11, 5))
    top, side = figure.subplots(1, 2)
    for view, (a, b), title in ((top, (0, 1), "top view"), (side, (0, 2), "side view")):
        for serial, pose in transforms.items():
            row, col = run.recordings.booth.position_of(serial)
            centre = axes_matrix @ pose[:3, 3]
            direction = axes_matrix @ pose[:3, 2] * ARROW_LENGTH_M
            view.plot(centre[a], centre[b], "o", color=f"C{row - 1}")
            view.arrow(centre[a], centre[b], direction[a], direction[b], color=f"C{row - 1}", width=0.004)
            view.annotate(f"{row}.{col}", (centre[a], centre[b]), textcoords="offset points", xytext=(4, 4))
            if truth is not None and serial in truth.T_reference_from_camera:
                true_centre = axes_matrix @ truth.T_reference_from_camera[serial][:3, 3]
                view.plot(true_centre[a], true_centre[b], "x", color="black", markersize=8)
        view.set_title(title + ("  (x = ground truth)" if truth else ""))
        view.set_xlabel("metres")
        view.set_aspect("equal", adjustable="datalim")
        view.grid(alpha=0.3)
    figure.suptitle(f"camera poses ({run.method}); colour = row, label = row.column")
    figure.tight_layout()
    figure.savefig(path, dpi=PLOT_DPI)


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value * PERCENT:.3f}"


def _camera_table(run: CalibrationRun, errors: GroundTruthErrors | None) -> list[str]:
    header = ("| camera | row | col | residual mm | residual deg | observations | depth scale | field RMS % | "
              "1-sigma deg | 1-sigma mm | held-out mm | held-out deg | predicted mm | predicted deg | verdict |")
    rule = "| --- " * 15 + "|"
    if errors is not None:
        header, rule = header + " error vs truth deg | error vs truth mm |", rule + " --- | --- |"
    lines = [header, rule]
    for camera in run.result.cameras:
        correction = camera.depth_correction
        line = (f"| {camera.serial} | {camera.row} | {camera.col} | {_fmt(camera.residual_mm)} | "
                f"{_fmt(camera.residual_deg, 3)} | {camera.observations} | {camera.total_depth_scale:.5f} | "
                f"{_percent(correction.field_rms if correction and correction.has_field else None)} | "
                f"{_fmt(camera.uncertainty_deg, 4)} | {_fmt(camera.uncertainty_mm, 3)} | "
                f"{_fmt(camera.heldout_mm)} | {_fmt(camera.heldout_deg, 3)} | "
                f"{_fmt(camera.predicted_mm)} | {_fmt(camera.predicted_deg, 3)} | {camera.verdict} |")
        if errors is not None:
            error = errors.camera(camera.serial)
            line += f" {error.rotation_deg:.3f} | {error.translation_mm:.2f} |"
        lines.append(line)
    for camera in run.result.uncalibrated:
        lines.append(f"| {camera.serial} | {camera.row} | {camera.col} | **not calibrated**: {camera.reason} |")
    return lines


def _table1(groups: list[GroupMetrics]) -> list[str]:
    lines = ["| group | positions | position error mm | angle error deg | edge error mm | plane angle error deg |",
             "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {g.name} | {g.positions} | {_fmt(g.position_error_mm)} | {_fmt(g.angle_error_deg, 3)} | "
              f"{_fmt(g.edge_error_mm)} | {_fmt(g.plane_angle_error_deg, 3)} |" for g in groups]
    return lines


def _outlier_stage(reason: str) -> str:
    if reason.startswith(PARTIAL_OUTLIER_PREFIX):
        return "partial-view outlier"
    return "global solve outlier" if reason.startswith(OUTLIER_PREFIX) else "RANSAC outlier"


def _verdicts(run: CalibrationRun) -> list[str]:
    """Why each camera got its verdict (the global method checks cameras on held-out positions)."""
    checked = [camera for camera in run.result.cameras if camera.verdict != UNCHECKED]
    if not checked:
        return []
    lines = ["## Verdicts (held-out positions)", "",
             "Positions were left out of the solve in folds and predicted; a camera's held-out error is its cube's "
             "distance and angle to the other cameras' cube there (RMS). Depth fields are kept only for cameras "
             "whose held-out error they lower.", "", "| camera | verdict | reason |", "| --- | --- | --- |"]
    lines += [f"| {camera.serial} | {camera.verdict} | {camera.verdict_reason} |" for camera in checked]
    return [*lines, ""]


def _baseline(run: CalibrationRun, truth: GroundTruth | None) -> list[str]:
    """The paper's graph solution the global method started from, against ground truth."""
    if run.initial is None or truth is None or not run.initial.cameras:
        return []
    errors = ground_truth_errors(run.initial.transforms, truth.T_reference_from_camera, run.initial.reference_camera)
    return [f"The paper's graph solution it started from: worst camera {errors.max_rotation_deg:.3f} deg / "
            f"{errors.max_translation_mm:.2f} mm, mean {errors.mean_rotation_deg:.3f} deg / "
            f"{errors.mean_translation_mm:.2f} mm.", ""]


def _scene_planes(run: CalibrationRun) -> list[str]:
    """The floor and walls the global solve tied the cameras' depth to, and those it left out."""
    planes, rejected = run.result.scene_planes, run.result.rejected_planes
    if not planes and not rejected:
        return []
    lines = ["## Scene planes (floor, walls) in the global solve", "",
             "Large planes outside the cube, each seen by several cameras, solved as one plane together with the "
             "cameras' depth fields; RMS is the cameras' points' distance to it.", ""]
    if planes:
        lines += ["| plane | normal (reference frame) | offset mm | cameras | points | RMS mm |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {k} | {' '.join(f'{c:+.3f}' for c in plane.normal)} | {plane.offset_m * M_TO_MM:.1f} | "
                  f"{len(plane.serials)}: {', '.join(plane.serials)} | {plane.points} | {plane.rms_mm:.2f} |"
                  for k, plane in enumerate(planes, start=1)]
    else:
        lines.append("None was used.")
    if rejected:
        lines += ["", "Left out: not flat (a curtain, a seam, a bulge), moved between captures, or cameras that "
                  "disagree about it. Normal and offset as the starting poses place it.", "",
                  "| normal (reference frame) | offset mm | cameras | views | reason |",
                  "| --- | --- | --- | --- | --- |"]
        lines += [f"| {' '.join(f'{c:+.3f}' for c in plane.normal)} | {plane.offset_m * M_TO_MM:.1f} | "
                  f"{', '.join(plane.serials)} | {plane.observations} | {plane.reason} |" for plane in rejected]
    return [*lines, ""]


def _booth_frame(run: CalibrationRun, frame: BoothFrame | None) -> list[str]:
    """The floor fit behind the booth frame, and every camera's height above the floor."""
    if frame is None:
        return []
    lines = ["## Booth frame (floor fit)", "",
             f"z up from the floor fitted to {len(frame.cameras)} cameras' floor points (RMS distance to the common "
             f"floor {frame.floor_rms_mm:.2f} mm), origin on the floor under the booth's centre, x towards the "
             "reference camera's pillar.", "",
             "| camera | height above floor m | its floor points' RMS mm |", "| --- | --- | --- |"]
    for camera in run.result.cameras:
        height = frame.in_booth(camera.T_reference_from_camera)[2, 3]
        lines.append(f"| {camera.serial} | {height:.4f} | {_fmt(frame.camera_floor_mm.get(camera.serial))} |")
    return [*lines, ""]


def _problems(run: CalibrationRun) -> list[str]:
    lines = ["## Observations left out", ""]
    rejected = sorted(run.rejected, key=lambda r: (r.position, r.serial))
    outliers = sorted(run.result.outliers, key=lambda r: (r.position, r.serial))
    if not rejected and not outliers:
        return [*lines, "None: every camera found the cube at every position it recorded.", ""]
    lines += ["| position | camera | stage | reason |", "| --- | --- | --- | --- |"]
    lines += [f"| {r.position} | {r.serial} | feature extraction | {r.reason} |" for r in rejected]
    lines += [f"| {o.position} | {o.serial} | {_outlier_stage(o.reason)} | {o.reason} |" for o in outliers]
    return [*lines, ""]


def write_report(run: CalibrationRun, out_dir: Path, truth: GroundTruth | None = None,
                 booth_frame: BoothFrame | None = None) -> Path:
    """Write ``report.md`` and its plots into ``out_dir`` (created); returns the Markdown path.

    ``booth_frame`` (``booth calibrate --frame booth``) adds the floor fit and camera heights.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = run.result
    errors = None
    if truth is not None and result.cameras:
        errors = ground_truth_errors(result.transforms, truth.T_reference_from_camera, result.reference_camera)
    plot_camera_poses(run, out_dir / POSES_PLOT, truth)
    booth_size = len(run.recordings.booth.serials)
    lines = [
        f"# Calibration report ({run.method})", "",
        f"Recordings: `{run.recordings.root}` ({len(run.recordings.positions)} positions, "
        f"{run.recordings.recording_count} recordings). Reference camera: {result.reference_camera}.", "",
        f"**{len(result.cameras)} of {booth_size} cameras calibrated.**", "",
    ]
    if errors is not None:
        lines += [f"Against ground truth: worst camera {errors.max_rotation_deg:.3f} deg / "
                  f"{errors.max_translation_mm:.2f} mm, mean {errors.mean_rotation_deg:.3f} deg / "
                  f"{errors.mean_translation_mm:.2f} mm.", ""]
        lines += _baseline(run, truth)
    lines += ["## Cameras", "", *_camera_table(run, errors), ""]
    lines += _verdicts(run)
    groups = [*result.metrics.rows, *result.metrics.row_pairs, result.metrics.total]
    lines += ["## Paper metrics (Table 1: cube reconstructed with this calibration)", "", *_table1(groups), ""]
    lines += _scene_planes(run)
    lines += _booth_frame(run, booth_frame)
    lines += _problems(run)
    lines += ["## Camera poses", "", f"![camera poses]({POSES_PLOT})", ""]
    times = {**run.stage_times_s, **{f"per observation: {k}": v for k, v in run.feature_stage_means_s().items()}}
    lines += ["## Time", "", "| stage | seconds |", "| --- | --- |"]
    lines += [f"| {name} | {seconds:.3f} |" for name, seconds in times.items()]
    path = out_dir / REPORT_FILE
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path

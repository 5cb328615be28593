"""Issue 5's accuracy benchmark: paper vs global (rigid + scale) vs global with depth self-calibration.

Run: ``.venv/bin/python -m pytest bench -m bench -s -k accuracy``. For each shipped scenario the
recording set is rendered, feature extraction runs once, and the methods are compared against the
ground truth: worst and median camera error (the reference camera, exact by definition, left out
of the median), the paper's Table 1 total, the worst depth-scale error and the runtime of the
whole method (reading and features included). The default model also ties each camera's depth
field to the floor and walls as shared planes; "cube only" is it without them
(``RefinementParams.scene_planes=False``), and the rigid + scale model uses none. The runtimes of
the models without planes leave out their extraction (its worker seconds over the worker count). Each global
model's own limit on the same data is measured with perfect point correspondences: every face
point replaced by the exact point on the true cube along its pixel's ray, and every plane point by
the exact point on its true floor or wall, distorted by exactly the renderer's scale bias and smooth
depth error, without noise. Results go to ``bench/results/accuracy_<scenario>.json``,
``bench/results/accuracy.md`` and ``bench/results/accuracy.png``.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure  # no pyplot: no global state

from bench.conftest import RESULTS, record
from calibration.camera_model import Intrinsics, deproject, project
from calibration.depth_model import refit_cube_pose
from calibration.metrics import ground_truth_errors
from calibration.observation import FACE_NORMALS_CUBE, CubeObservation, FacePlane
from calibration.refinement import RefinementParams, refine_global_details
from calibration.result import CalibrationResult
from calibration.scene_planes import ScenePlane, fit_plane, plane_in_frame
from calibration.transforms import invert_transform
from cameras.booth_config import BoothConfig
from cameras.virtual_booth import build_booth, load_scenario
from cameras.virtual_booth.layout import Box, smooth_error_field
from service.pipeline import CalibrationRun, refine, run_calibration

pytestmark = pytest.mark.bench

SCENARIOS = ("quick", "standard", "hard")
METHODS = ("paper", "global rigid+scale", "global + depth, cube only", "global + depth self-calibration")
WORKERS = 2
PERCENT = 100.0
# Issue 5's "Must reach" bounds.
STANDARD_MAX_ROTATION_DEG = 0.10
STANDARD_MAX_TRANSLATION_MM = 1.5
PAPER_IMPROVEMENT = 3.0  # the default method's worst camera at least this much better than the paper's
RIGID_LIMIT_RATIO = 1.2  # global rigid + scale within this factor of that model's own limit
HARD_MAX_ROTATION_DEG = 0.2
HARD_MAX_TRANSLATION_MM = 2.5
HARD_SCALE_TOLERANCE = 0.001
RUNTIME_RATIO = 2.0  # the whole default method against the paper method alone
PLOT_DPI = 110


@dataclass(frozen=True, slots=True)
class MethodRow:
    """One method on one scenario (errors against ground truth; runtime in seconds)."""

    scenario: str
    method: str
    cameras: int
    max_rotation_deg: float
    median_rotation_deg: float
    max_translation_mm: float
    median_translation_mm: float
    table1_mm: float | None
    table1_deg: float | None
    max_scale_error_percent: float
    runtime_s: float


def _row(scenario: str, method: str, result: CalibrationResult, truth: Mapping, runtime_s: float) -> MethodRow:
    transforms = {s: np.asarray(m) for s, m in truth["T_reference_from_camera"].items()}
    errors = ground_truth_errors(result.transforms, transforms, result.reference_camera)
    others = [e for e in errors.cameras if e.serial != result.reference_camera]
    scales = truth["depth_scale_true"]
    scale_errors = [abs(c.total_depth_scale / scales[c.serial] - 1) for c in result.cameras]
    total = result.metrics.total
    return MethodRow(
        scenario=scenario,
        method=method,
        cameras=len(result.cameras),
        max_rotation_deg=errors.max_rotation_deg,
        median_rotation_deg=float(np.median([e.rotation_deg for e in others])),
        max_translation_mm=errors.max_translation_mm,
        median_translation_mm=float(np.median([e.translation_mm for e in others])),
        table1_mm=total.position_error_mm,
        table1_deg=total.angle_error_deg,
        max_scale_error_percent=float(max(scale_errors) * PERCENT),
        runtime_s=runtime_s,
    )


def _plane(points: np.ndarray, towards: np.ndarray) -> FacePlane:
    centroid = points.mean(axis=0)
    normal = np.linalg.svd(points - centroid, full_matrices=False)[2][2]
    normal = normal if normal @ towards > 0 else -normal
    return FacePlane(normal, centroid, points, float(np.sqrt(np.mean(((points - centroid) @ normal) ** 2))))


def enclosure_planes(truth: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """The virtual booth's floor, ceiling and walls: inward normals (6, 3), offsets (6,), world frame."""
    booth = build_booth(load_scenario(truth["scenario"]), truth["seed"])
    room = next(p for p in booth.static_scene if isinstance(p, Box) and p.inside)
    axes, centre = room.world_from_box[:3, :3], room.world_from_box[:3, 3]
    normals = np.concatenate([-axes.T, axes.T])  # +x, +y, +z faces seen from inside, then -x, -y, -z
    offsets = np.concatenate([-(axes.T @ centre + room.half_extents_m), axes.T @ centre - room.half_extents_m])
    return normals, offsets


def _perfect_plane(plane: ScenePlane, camera_from_world: np.ndarray, world_planes: tuple[np.ndarray, np.ndarray],
                   intrinsics: Intrinsics, distortion: np.ndarray) -> ScenePlane:
    """A scene plane's points moved along their rays onto the true floor or wall it is, then distorted
    by ``distortion`` (N,) (recorded / true depth, booth.toml's factor included). It keeps the measured
    plane's scatter, which weighs its points in the solve as the measured ones are weighed."""
    true = [plane_in_frame(n, d, camera_from_world) for n, d in zip(*world_planes, strict=True)]
    normal, offset = max(true, key=lambda candidate: candidate[0] @ plane.normal - abs(candidate[1] - plane.offset_m))
    rays = deproject(intrinsics, plane.pixels, np.ones(len(plane.pixels)))
    points = rays * (offset / (rays @ normal) * distortion)[:, None]
    fitted, fitted_offset, _ = fit_plane(points, np.zeros(3))
    return ScenePlane(fitted, fitted_offset, points, plane.pixels, plane.rms_m, plane.inliers)


def perfect_observation(
    observation: CubeObservation, truth: Mapping, intrinsics: Intrinsics, booth_factor: float,
    world_planes: tuple[np.ndarray, np.ndarray],
) -> CubeObservation:
    """The observation with exact correspondences: each face point moved along its pixel's ray onto
    the true cube, each scene plane point onto its true floor or wall, then given exactly the
    renderer's scale bias and smooth depth error (no noise)."""
    serial = observation.serial
    camera_from_cube = invert_transform(np.asarray(truth["T_reference_from_camera"][serial])) @ np.asarray(
        truth["T_reference_from_cube"][observation.position]
    )
    true_normals = FACE_NORMALS_CUBE @ camera_from_cube[:3, :3].T
    coeffs = tuple(tuple(row) for row in truth["smooth_depth_error"]["coeffs"][serial])
    bias = 1.0 / truth["depth_scale_true"][serial]
    faces = []
    for k, face in enumerate(observation.faces):
        normal = true_normals[np.argmax(true_normals @ observation.camera_from_cube[:3, k])]
        offset = normal @ camera_from_cube[:3, 3] + observation.edge_m / 2
        pixels = project(intrinsics, face.points)
        rays = deproject(intrinsics, pixels, np.ones(len(pixels)))
        true_depth = offset / (rays @ normal)
        u, v = pixels[:, 0] / (intrinsics.width - 1), pixels[:, 1] / (intrinsics.height - 1)
        recorded = true_depth * bias * (1 + smooth_error_field(coeffs, u, v))
        faces.append(_plane(rays * (recorded * booth_factor)[:, None], face.normal))
    points = [face.points for face in faces]
    pose = refit_cube_pose(observation.camera_from_cube, points, observation.edge_m)
    camera_from_world = invert_transform(np.asarray(truth["T_world_from_camera"][serial]))
    planes = []
    for plane in observation.scene_planes:
        u, v = plane.pixels[:, 0] / (intrinsics.width - 1), plane.pixels[:, 1] / (intrinsics.height - 1)
        distortion = bias * (1 + smooth_error_field(coeffs, u, v)) * booth_factor
        planes.append(_perfect_plane(plane, camera_from_world, world_planes, intrinsics, distortion))
    return replace(
        observation, camera_from_cube=pose, faces=tuple(faces), scene_planes=tuple(planes)
    )


def model_limits(run: CalibrationRun, truth: Mapping) -> dict[str, dict[str, float]]:
    """Worst camera error (deg, mm) of each global model fitted to perfect correspondences."""
    assert run.initial is not None
    intrinsics = run.depth_intrinsics
    booth: BoothConfig = run.recordings.booth
    world_planes = enclosure_planes(truth)
    perfect = [
        perfect_observation(o, truth, intrinsics[o.serial], booth.depth_scale.get(o.serial, 1.0), world_planes)
        for o in run.observations
        if o.serial in intrinsics and o.position in truth["T_reference_from_cube"]
    ]
    transforms = {s: np.asarray(m) for s, m in truth["T_reference_from_camera"].items()}
    limits = {}
    for name, params in zip(METHODS[1:], _global_models(holdout_folds=0), strict=True):
        details = refine_global_details(perfect, run.initial, params, intrinsics)
        poses = {s: c.T_reference_from_camera for s, c in details.fit.solution.cameras.items()}
        errors = ground_truth_errors(poses, transforms, run.initial.reference_camera)
        limits[name] = {"max_rotation_deg": errors.max_rotation_deg, "max_translation_mm": errors.max_translation_mm}
    return limits


def _global_models(**settings: int) -> tuple[RefinementParams, RefinementParams, RefinementParams]:
    """Parameters of the global models of ``METHODS[1:]``, in that order (the last is the default)."""
    return (
        RefinementParams(depth_self_calibration=False, **settings),
        RefinementParams(scene_planes=False, **settings),
        RefinementParams(**settings),
    )


def measure(scenario: str, recordings: Path) -> dict:
    """Every method on one recording set (see the module docstring)."""
    truth = json.loads((recordings / "ground_truth.json").read_text(encoding="utf-8"))
    run = run_calibration(recordings, "global", workers=WORKERS)
    assert run.initial is not None
    times = run.stage_times_s
    planes_s = sum(o.timings_s.get("planes", 0.0) for o in run.outcomes) / WORKERS
    paper_s = times["read_and_features"] - planes_s + times["graph_calibration"]
    rows = [_row(scenario, METHODS[0], run.initial, truth, paper_s)]
    for name, params in zip(METHODS[1:-1], _global_models()[:-1], strict=True):
        started = time.perf_counter()
        refined = refine(run.observations, run.initial, run.recordings.booth, params, run.depth_intrinsics)
        rows.append(_row(scenario, name, refined.result, truth, paper_s + time.perf_counter() - started))
    rows.append(_row(scenario, METHODS[-1], run.result, truth, float(sum(times.values()))))
    return {
        "scenario": scenario,
        "rows": [asdict(row) for row in rows],
        "model_limits": model_limits(run, truth),
        "stage_s": {**{k: round(v, 2) for k, v in times.items()}, "planes_in_features": round(planes_s, 2)},
        "scene_planes": [
            {"cameras": len(plane.serials), "points": plane.points, "rms_mm": round(plane.rms_mm, 2)}
            for plane in run.result.scene_planes
        ],
        "field_cameras": sum(
            c.depth_correction is not None and c.depth_correction.has_field for c in run.result.cameras
        ),
        "verdicts": {v: sum(c.verdict == v for c in run.result.cameras) for v in ("ok", "weak", "failed")},
        "machine": machine(),
    }


def machine() -> str:
    """Where the figures were measured (the load matters: the machine may be shared)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{platform.platform()}, {os.cpu_count()} cores, {platform.python_version()}, load {load:.1f}"


def _stored() -> list[dict]:
    return [
        json.loads(path.read_text(encoding="utf-8"))
        for scenario in SCENARIOS
        if (path := RESULTS / f"accuracy_{scenario}.json").is_file()
    ]


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def write_table(results: Sequence[dict]) -> Path:
    """bench/results/accuracy.md from every scenario measured so far."""
    lines = [
        "# Accuracy against ground truth (issue 5)",
        "",
        "Command: `.venv/bin/python -m pytest bench -m bench -s -k accuracy`. Worst / median camera error "
        "(median without the reference camera), the paper's Table 1 total (cube reconstructed by all cameras), "
        "the worst depth-scale error against the injected one, and the runtime of the whole method "
        "(reading and feature extraction included).",
        "",
        "| scenario | method | cameras | max deg | median deg | max mm | median mm | Table 1 mm | Table 1 deg | "
        "max scale error % | runtime s |",
        "| --- " * 11 + "|",
    ]
    for result in results:
        for row in result["rows"]:
            lines.append(
                f"| {row['scenario']} | {row['method']} | {row['cameras']} | {row['max_rotation_deg']:.3f} | "
                f"{row['median_rotation_deg']:.3f} | {row['max_translation_mm']:.2f} | "
                f"{row['median_translation_mm']:.2f} | {_fmt(row['table1_mm'], 2)} | {_fmt(row['table1_deg'], 3)} | "
                f"{row['max_scale_error_percent']:.3f} | {row['runtime_s']:.1f} |"
            )
    lines += [
        "",
        "Model limits: the same models fitted to perfect correspondences (exact points on the true cube "
        "with exactly the rendered depth errors, no noise), worst camera:",
        "",
        "| scenario | model | max deg | max mm |",
        "| --- | --- | --- | --- |",
    ]
    for result in results:
        for name, limit in result["model_limits"].items():
            lines.append(
                f"| {result['scenario']} | {name} | {limit['max_rotation_deg']:.3f} | "
                f"{limit['max_translation_mm']:.2f} |"
            )
    lines += ["", "Measured on: " + "; ".join(f"{r['scenario']}: {r['machine']}" for r in results), ""]
    path = RESULTS / "accuracy.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def write_plot(results: Sequence[dict]) -> Path:
    """bench/results/accuracy.png: worst camera rotation and translation error and runtime per method."""
    figure = Figure(figsize=(13, 4.2))
    axes = figure.subplots(1, 3)
    width = 0.8 / len(METHODS)
    positions = np.arange(len(results))
    for k, method in enumerate(METHODS):
        # A scenario measured before a method existed has no bar for it.
        rows = [next((r for r in result["rows"] if r["method"] == method), None) for result in results]
        for axis, key in zip(axes, ("max_rotation_deg", "max_translation_mm", "runtime_s"), strict=True):
            offset = (k - (len(METHODS) - 1) / 2) * width
            values = [np.nan if r is None else r[key] for r in rows]
            axis.bar(positions + offset, values, width, label=method, color=f"C{k}")
    titles = ("worst camera rotation error (deg)", "worst camera translation error (mm)", "runtime (s)")
    for axis, title in zip(axes, titles, strict=True):
        axis.set_xticks(positions, [r["scenario"] for r in results])
        axis.set_title(title)
        axis.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize="small")
    figure.suptitle("paper vs global (rigid + scale) vs global with depth self-calibration, against ground truth")
    figure.tight_layout()
    path = RESULTS / "accuracy.png"
    figure.savefig(path, dpi=PLOT_DPI)
    return path


@pytest.fixture(params=SCENARIOS)
def scenario_set(request: pytest.FixtureRequest) -> tuple[str, Path]:
    name = request.param
    return name, request.getfixturevalue(f"{name}_set")


def test_accuracy(scenario_set: tuple[str, Path]) -> None:
    scenario, recordings = scenario_set
    result = measure(scenario, recordings)
    record(f"accuracy_{scenario}", result)
    write_table(_stored())
    write_plot(_stored())
    paper, rigid, cube_only, depth = (MethodRow(**row) for row in result["rows"])
    limit = result["model_limits"][METHODS[1]]

    assert paper.cameras == rigid.cameras == cube_only.cameras == depth.cameras == 12
    assert depth.runtime_s <= RUNTIME_RATIO * paper.runtime_s, (depth.runtime_s, paper.runtime_s)
    if scenario == "standard":
        assert depth.max_rotation_deg <= STANDARD_MAX_ROTATION_DEG, depth
        assert depth.max_translation_mm <= STANDARD_MAX_TRANSLATION_MM, depth
        assert paper.max_rotation_deg >= PAPER_IMPROVEMENT * depth.max_rotation_deg, (paper, depth)
        assert paper.max_translation_mm >= PAPER_IMPROVEMENT * depth.max_translation_mm, (paper, depth)
        assert rigid.max_rotation_deg <= RIGID_LIMIT_RATIO * limit["max_rotation_deg"], (rigid, limit)
        assert rigid.max_translation_mm <= RIGID_LIMIT_RATIO * limit["max_translation_mm"], (rigid, limit)
    if scenario == "hard":
        assert depth.max_rotation_deg <= HARD_MAX_ROTATION_DEG, depth
        assert depth.max_translation_mm <= HARD_MAX_TRANSLATION_MM, depth
        assert depth.max_scale_error_percent <= HARD_SCALE_TOLERANCE * PERCENT, depth

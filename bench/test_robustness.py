"""Issue 15's robustness matrix: the calibration on booths whose faults are not the renderer's own.

Each row is a virtual booth (``standard``, ``hard`` or ``partial_views``) with one depth-error
shape at a realistic amplitude in place of the renderer's own cosine field, or all of them at
once (amplitudes from the shipped ``depth_shapes`` scenario: disparity offset 0.08 px, tilt,
ripple, bowl and 15 px pattern at 0.1 % of depth RMS each), plus rows with the colour effects of
``colour_realism``, the curtain and open side of ``curtain_open``, and the ``other_booth`` layout.
Every row is rendered with seeds that nothing was tuned on: the tests use 3, 5, 7 and 11, the
accuracy bench (which the method was tuned against) 1; the matrix uses 9001 (``ROBUSTNESS_SEEDS=
9001,9002`` for more; each seed renders the same booth under every shape, so rows compare shapes).

For each row: the paper's method, global rigid + scale, and the default; worst and median
camera against ground truth (the reference camera, exact by definition, left out of the
median); how many cameras got calibrated; the default's verdicts and how well they tell the
truth: a camera is truly bad when its true error exceeds 1.5 mm or 0.1 deg (an uncalibrated
camera counts as bad and as flagged), "flagged" is any verdict but ok, precision = flagged and
bad / flagged, recall = flagged and bad / bad; and the default's calibration time against the
time needed only to decode the recordings (same two worker processes). The issue's targets are
asserted after the row is recorded: <= 0.10 deg / 1.5 mm worst camera on standard-like booths,
<= 0.2 deg / 2.5 mm on ``hard``; not worse than rigid + scale; every camera calibrated; no truly
bad camera called ok; time <= 1.5x decoding.

Run: ``.venv/bin/python -m pytest bench/test_robustness.py -m bench -s -k full`` (the matrix,
hours), one row with ``-k full-standard-tilt``, the fast developer variant of a row (the same
booth at 424 x 240, one frame, 2 captures per height: a few minutes) with ``-k
quick-standard-tilt``. Set ``BENCH_SETS_DIR`` to keep rendered sets and their feature extraction
(``<serial>.features.npz``, keyed by the extraction code) between runs; a set is rendered again
when its scenario or the renderer's code changes. With kept features the time ratio is the one
measured when they were made (``time.fresh`` false); ``ROBUSTNESS_FRESH=1`` extracts again. A
full-size set takes about 1.6 GB (a quick one 0.1 GB): without ``BENCH_SETS_DIR``, or with
``ROBUSTNESS_KEEP_FULL=0``, each full-size set is removed once its row is measured.
Results: ``bench/results/robustness_<size>.json`` (a row run alone replaces its entry) and
``bench/results/robustness.md``.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.conftest import RESULTS, REUSE_SETS_ENV
from bench.decode import decode_only
from bench.test_accuracy import machine
from calibration.metrics import ground_truth_errors
from calibration.observation import CubeObservation
from calibration.refinement import RefinementParams
from calibration.result import CalibrationResult
from cameras.isolation import map_isolated
from cameras.synth import synthesize
from cameras.virtual_booth.scenario import SCENARIO_DIR
from service.pipeline import CalibrationRun, booth_feature_params, keep_extractions, refine, run_calibration

pytestmark = pytest.mark.bench

SEEDS_ENV = "ROBUSTNESS_SEEDS"
FRESH_ENV = "ROBUSTNESS_FRESH"
KEEP_FULL_ENV = "ROBUSTNESS_KEEP_FULL"  # "0": remove a full-size set (about 1.6 GB) once its row is measured
MATRIX_SEEDS = (9001,)
WORKERS = 2
BASES = ("standard", "hard", "partial_views")
SHAPES = ("own", "disparity", "tilt", "ripple", "bowl", "pattern", "all")
EXTRA_ROWS = (("standard", "colour"), ("standard", "scene"), ("other_booth", "as_shipped"))
SHAPE_FIELDS = {  # the [depth_error] fields of depth_shapes.toml each single-shape row takes
    "disparity": ("disparity_offset_px",),
    "tilt": ("tilt_rms",),
    "ripple": ("ripple_rms", "ripple_cycles"),
    "bowl": ("bowl_rms", "bowl_centre_offset"),
    "pattern": ("pattern_rms", "pattern_blob_px"),
}
METHODS = ("paper", "global rigid+scale", "default")
# The quick-sized variant: the same booth at half resolution, one frame, 2 captures per height.
# Disparity offsets and pattern blobs are in pixels: halved with the resolution, the same physical error.
QUICK_SIZE = {
    "frames_per_position": 1,
    "depth": {"width": 424, "height": 240},
    "color": {"width": 424, "height": 240},
    "noise": {"hole_blob_px": 5.0},
    "cube": {"captures_per_height": 2},
}
QUICK_PIXEL_SCALE = 0.5
PIXEL_FIELDS = ("disparity_offset_px", "pattern_blob_px")
# Issue 15's targets (worst camera against ground truth)
BAD_MM, BAD_DEG = 1.5, 0.1  # a camera beyond either is "truly bad" and must not be called ok
STANDARD_TARGET = (0.10, 1.5)  # deg, mm
HARD_TARGET = (0.2, 2.5)
NOT_WORSE_SLACK = 1.05  # the default within 5 % of rigid + scale counts as not worse
TIME_RATIO_TARGET = 1.5
TIMING_FILE = "robustness_timing.json"
ROW_TIMEOUT_S = 3 * 3600  # a full-size row renders ~300 recordings and calibrates them, on a loaded machine
RENDERER_SOURCES = ("layout.py", "render.py", "scenario.py")


# --------------------------------------------------------------------------------------------
# Rows and their scenarios


def _shipped(name: str) -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8"))


def _merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        merged[key] = _merge(merged[key], value) if isinstance(value, Mapping) and isinstance(merged.get(key), dict) \
            else value
    return merged


def row_scenario(base: str, shape: str, size: str) -> dict[str, Any]:
    """The scenario (a dict for a .json file) of one matrix row at ``size`` "full" or "quick"."""
    shapes = _shipped("depth_shapes")
    scenario: dict[str, Any] = {"base": base, "name": f"{base}-{shape}" + ("-quick" if size == "quick" else "")}
    if shape == "all":
        scenario |= {"noise": {"smooth_error_rms": shapes["noise"]["smooth_error_rms"]},
                     "depth_error": dict(shapes["depth_error"])}
    elif shape in SHAPE_FIELDS:
        scenario |= {"noise": {"smooth_error_rms": 0.0},
                     "depth_error": {field: shapes["depth_error"][field] for field in SHAPE_FIELDS[shape]}}
    elif shape == "colour":
        scenario["color_effects"] = _shipped("colour_realism")["color_effects"]
    elif shape == "scene":
        scenario["walls"] = _shipped("curtain_open")["walls"]
    if size == "quick":
        scenario = _merge(scenario, QUICK_SIZE)
        depth_error = scenario.get("depth_error", {})
        if base == "other_booth":  # its shapes come from its own base chain
            depth_error = dict(shapes["depth_error"])
            scenario["depth_error"] = depth_error
        for field in PIXEL_FIELDS:
            if field in depth_error:
                depth_error[field] = depth_error[field] * QUICK_PIXEL_SCALE
    return scenario


ROWS = [(base, shape) for base in BASES for shape in SHAPES] + list(EXTRA_ROWS)


def _seeds() -> tuple[int, ...]:
    text = os.environ.get(SEEDS_ENV, "")
    return tuple(int(seed) for seed in text.split(",") if seed.strip()) or MATRIX_SEEDS


def _renderer_sha256() -> str:
    digest = hashlib.sha256()
    for name in RENDERER_SOURCES:
        digest.update((SCENARIO_DIR.parent / name).read_bytes())
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def rendered_set(folder: Path, scenario: dict[str, Any], seed: int) -> tuple[Path, float | None]:
    """The recording set of ``scenario`` at ``seed`` under ``folder``, rendered unless a set of
    the same scenario, seed and renderer code is there already; and the render time (s, None if reused)."""
    key = hashlib.sha256((json.dumps(scenario, sort_keys=True) + _renderer_sha256()).encode()).hexdigest()[:12]
    root = folder / f"{scenario['name']}-s{seed}-{key}"
    if (root / "ground_truth.json").is_file():  # synthesize renames a set into place only when complete
        return root, None
    folder.mkdir(parents=True, exist_ok=True)
    scenario_file = folder / f"{root.name}.json"
    scenario_file.write_text(json.dumps(scenario, indent=1), encoding="utf-8")
    started = time.perf_counter()
    synthesize(root, scenario=str(scenario_file), seed=seed, workers=WORKERS)
    return root, time.perf_counter() - started


# --------------------------------------------------------------------------------------------
# Measuring


def decode_time_s(run: CalibrationRun) -> float:
    """Wall time to decode every recording of the run's set in the same worker processes."""
    paths = [(path,) for files in run.recordings.positions.values() for path in files.values()]
    started = time.perf_counter()
    results = map_isolated(decode_only, paths, WORKERS)
    elapsed = time.perf_counter() - started
    failed = [r for r in results if isinstance(r, BaseException)]
    assert not failed, failed[:3]
    return elapsed


def method_summary(result: CalibrationResult, truth: Mapping[str, Any]) -> dict[str, Any]:
    """Worst and median camera error against ground truth, and how many cameras were calibrated."""
    transforms = {s: np.asarray(m) for s, m in truth["T_reference_from_camera"].items()}
    errors = ground_truth_errors(result.transforms, transforms, result.reference_camera)
    others = [e for e in errors.cameras if e.serial != result.reference_camera]
    worst = max(errors.cameras, key=lambda e: e.translation_mm)
    return {
        "cameras": len(result.cameras),
        "of": len(transforms),
        "max_rotation_deg": errors.max_rotation_deg,
        "median_rotation_deg": float(np.median([e.rotation_deg for e in others])) if others else 0.0,
        "max_translation_mm": errors.max_translation_mm,
        "median_translation_mm": float(np.median([e.translation_mm for e in others])) if others else 0.0,
        "worst_camera": worst.serial,
        "per_camera": {e.serial: {"deg": e.rotation_deg, "mm": e.translation_mm} for e in errors.cameras},
    }


def verdict_truth(result: CalibrationResult, summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    """The default's verdicts against the truth (see the module docstring)."""
    errors = summary["per_camera"]
    verdicts = {c.serial: c.verdict for c in result.cameras}
    serials = list(truth["T_reference_from_camera"])
    bad = {s for s in serials if s not in errors or errors[s]["mm"] > BAD_MM or errors[s]["deg"] > BAD_DEG}
    flagged = {s for s in serials if verdicts.get(s, "uncalibrated") != "ok"}
    counts = {v: sum(verdicts.get(s, "uncalibrated") == v for s in serials) for v in ("ok", "weak", "failed")}
    counts["uncalibrated"] = sum(s not in verdicts for s in serials)
    return {
        "verdicts": counts,
        "truly_bad": len(bad),
        "bad_called_ok": sorted(bad - flagged),
        "precision": len(bad & flagged) / len(flagged) if flagged else None,
        "recall": len(bad & flagged) / len(bad) if bad else None,
        "per_camera": {c.serial: {"verdict": c.verdict, "heldout_mm": c.heldout_mm, "heldout_deg": c.heldout_deg,
                                  "reason": c.verdict_reason} for c in result.cameras},
    }


def _timing(root: Path, run: CalibrationRun, fresh: bool) -> dict[str, Any]:
    """Calibration vs decode time; measured now when the features were extracted now, else the
    figures kept from the run that extracted them (with this run's solve time)."""
    times = run.stage_times_s
    solve_s = float(sum(v for k, v in times.items() if k != "read_and_features"))
    stored_path = root / TIMING_FILE
    if fresh:
        decode_s = decode_time_s(run)
        values = {"decode_s": decode_s, "read_and_features_s": times["read_and_features"],
                  "measured_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                  "load": os.getloadavg()[0]}
        stored_path.write_text(json.dumps(values, indent=1), encoding="utf-8")
    elif stored_path.is_file():
        values = json.loads(stored_path.read_text(encoding="utf-8"))
    else:
        return {"fresh": False, "solve_s": solve_s}
    calibration_s = values["read_and_features_s"] + solve_s
    return {"fresh": fresh, "decode_s": values["decode_s"], "read_and_features_s": values["read_and_features_s"],
            "solve_s": solve_s, "calibration_s": calibration_s, "ratio": calibration_s / values["decode_s"],
            "measured_at": values["measured_at"], "load_at_extraction": values["load"]}


def measure_row(base: str, shape: str, size: str, seed: int, folder: Path) -> dict[str, Any]:
    """Render (or reuse) one row's set, calibrate it with every method and judge the verdicts."""
    scenario = row_scenario(base, shape, size)
    root, render_s = rendered_set(folder, scenario, seed)
    truth = json.loads((root / "ground_truth.json").read_text(encoding="utf-8"))
    if os.environ.get(FRESH_ENV) == "1":
        for kept in root.glob("*/*.features.npz"):
            kept.unlink()
    run = run_calibration(root, "global", workers=WORKERS)
    fresh = any("kept" not in o.timings_s for o in run.outcomes if o.timings_s)
    if fresh:
        keep_extractions(run.recordings, booth_feature_params(run.recordings.booth, scene_planes=True), run.outcomes)
    assert run.initial is not None
    rigid = refine(run.observations, run.initial, run.recordings.booth,
                   RefinementParams(depth_self_calibration=False), run.depth_intrinsics).result
    methods = {"paper": run.initial, "global rigid+scale": rigid, "default": run.result}
    summaries = {name: method_summary(result, truth) for name, result in methods.items()}
    three_faces = {s: sum(s in seen for seen in truth["three_face_views"].values())
                   for s in truth["T_reference_from_camera"]}
    return {
        "row": f"{base}-{shape}", "base": base, "shape": shape, "size": size, "seed": seed,
        "scenario": scenario,
        "set": root.name,
        "observations": len([o for o in run.outcomes if isinstance(o.result, CubeObservation)]),
        "rejected": len(run.rejected),
        "min_three_face_positions": min(three_faces.values()),
        "methods": summaries,
        "default_verdicts": verdict_truth(run.result, summaries["default"], truth),
        "uncalibrated": {c.serial: c.reason for c in run.result.uncalibrated},
        "time": {**_timing(root, run, fresh), "render_s": render_s},
        "machine": machine(),
    }


# --------------------------------------------------------------------------------------------
# Results


def _results_path(size: str) -> Path:
    return RESULTS / f"robustness_{size}.json"


def _stored(size: str) -> list[dict[str, Any]]:
    path = _results_path(size)
    return json.loads(path.read_text(encoding="utf-8"))["rows"] if path.is_file() else []


def store_row(row: dict[str, Any]) -> None:
    """Add one row to bench/results/robustness_<size>.json (replacing its earlier entry)."""
    rows = [r for r in _stored(row["size"]) if (r["row"], r["seed"]) != (row["row"], row["seed"])] + [row]
    order = {f"{b}-{s}": k for k, (b, s) in enumerate(ROWS)}
    rows.sort(key=lambda r: (order.get(r["row"], len(order)), r["seed"]))
    RESULTS.mkdir(exist_ok=True)
    _results_path(row["size"]).write_text(json.dumps({"rows": rows}, indent=1) + "\n", encoding="utf-8")
    print("\n" + "\n".join(table_lines([row])))


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_lines(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown table: one line per row and method; verdicts and time on the default's line."""
    lines = [
        "| row | seed | method | cameras | max deg | median deg | max mm | median mm | "
        "verdicts ok/weak/failed/none | bad called ok | precision | recall | time / decode |",
        "| --- " * 13 + "|",
    ]
    for row in rows:
        verdicts = row["default_verdicts"]
        for method in METHODS:
            summary = row["methods"][method]
            extra = ["", "", "", "", ""]
            if method == "default":
                counts = verdicts["verdicts"]
                ratio = row["time"].get("ratio")
                extra = [
                    f"{counts['ok']}/{counts['weak']}/{counts['failed']}/{counts['uncalibrated']}",
                    f"{len(verdicts['bad_called_ok'])} of {verdicts['truly_bad']}",
                    _fmt(verdicts["precision"], 2), _fmt(verdicts["recall"], 2),
                    "-" if ratio is None else f"{ratio:.2f}x" + ("" if row["time"]["fresh"] else " (kept)"),
                ]
            lines.append(
                f"| {row['row']} | {row['seed']} | {method} | {summary['cameras']}/{summary['of']} | "
                f"{summary['max_rotation_deg']:.3f} | {summary['median_rotation_deg']:.3f} | "
                f"{summary['max_translation_mm']:.2f} | {summary['median_translation_mm']:.2f} | "
                + " | ".join(extra) + " |"
            )
    return lines


def summary_lines(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Compact markdown table (the README's): worst camera of each method, the default's median,
    calibrated cameras, verdicts and their truth, and time, one line per row."""
    lines = [
        "| row | paper worst deg / mm | rigid + scale worst | default worst | default median | calibrated | "
        "ok/weak/failed | bad called ok | precision / recall | time / decode |",
        "| --- " * 10 + "|",
    ]

    def worst(summary: Mapping[str, Any]) -> str:
        return f"{summary['max_rotation_deg']:.3f} / {summary['max_translation_mm']:.2f}"

    for row in rows:
        methods, verdicts = row["methods"], row["default_verdicts"]
        default, counts = methods["default"], verdicts["verdicts"]
        ratio = row["time"].get("ratio")
        lines.append(
            f"| {row['row']}{'' if len(rows) == len({r['row'] for r in rows}) else ' s' + str(row['seed'])} | "
            f"{worst(methods['paper'])} | {worst(methods['global rigid+scale'])} | **{worst(default)}** | "
            f"{default['median_rotation_deg']:.3f} / {default['median_translation_mm']:.2f} | "
            f"{default['cameras']}/{default['of']} | {counts['ok']}/{counts['weak']}/{counts['failed']} | "
            f"{len(verdicts['bad_called_ok'])} of {verdicts['truly_bad']} | "
            f"{_fmt(verdicts['precision'], 2)} / {_fmt(verdicts['recall'], 2)} | "
            + ("-" if ratio is None else f"{ratio:.1f}x") + " |"
        )
    return lines


def _machines(rows: Sequence[dict[str, Any]]) -> str:
    """The machines the rows ran on, with the range of load they saw (the figure after "load")."""
    platforms = sorted({r["machine"].rsplit(", load", 1)[0] for r in rows})
    loads = [float(r["machine"].rsplit("load ", 1)[1]) for r in rows if "load " in r["machine"]]
    span = f", load {min(loads):.1f}-{max(loads):.1f}" if loads else ""
    return "; ".join(platforms) + span


def write_table() -> Path:
    """bench/results/robustness.md from every row measured so far, full size first."""
    lines = [
        "# Robustness matrix (issue 15)",
        "",
        "Worst / median camera error against ground truth (median without the reference camera) of the paper's "
        "method, global rigid + scale and the default; the default's verdicts (none = not calibrated), the truly "
        f"bad cameras (true error > {BAD_MM} mm or {BAD_DEG} deg) it called ok, verdict precision and recall for "
        "finding them, and its calibration time over the time to decode the recordings. Shapes: own = the "
        "renderer's cosine field; disparity 0.08 px, tilt, ripple, bowl, pattern each alone at 0.1 % RMS; all = "
        "all of them and the cosine field; colour = colour_realism's effects; scene = curtain_open's walls. "
        "See bench/test_robustness.py.",
        "",
    ]
    for size, title in (("full", "Full size (848 x 480, 6 heights x 4 captures)"),
                        ("quick", "Quick-sized developer variant (424 x 240, 6 heights x 2 captures, 1 frame)")):
        rows = _stored(size)
        if rows:
            lines += [f"## {title}", "", *summary_lines(rows), "", "Every method:", "", *table_lines(rows), "",
                      "Measured on: " + _machines(rows), ""]
    path = RESULTS / "robustness.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


# --------------------------------------------------------------------------------------------
# The matrix


@pytest.fixture(scope="session")
def sets_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = os.environ.get(REUSE_SETS_ENV)
    return Path(folder) / "robustness" if folder else tmp_path_factory.mktemp("robustness")


def _cases() -> list[Any]:
    return [
        pytest.param(base, shape, size, seed, id=f"{size}-{base}-{shape}" + (f"-s{seed}" if len(_seeds()) > 1 else ""))
        for size in ("full", "quick")
        for base, shape in ROWS
        for seed in _seeds()
    ]


@pytest.mark.timeout(ROW_TIMEOUT_S)
@pytest.mark.parametrize(("base", "shape", "size", "seed"), _cases())
def test_robustness(base: str, shape: str, size: str, seed: int, sets_folder: Path) -> None:
    keep = os.environ.get(REUSE_SETS_ENV) and os.environ.get(KEEP_FULL_ENV, "1") != "0"
    row = measure_row(base, shape, size, seed, sets_folder)
    if size == "full" and not keep:
        shutil.rmtree(sets_folder / row["set"])
    store_row(row)
    write_table()
    default, rigid = row["methods"]["default"], row["methods"]["global rigid+scale"]
    target_deg, target_mm = HARD_TARGET if base == "hard" else STANDARD_TARGET
    failures = []
    if default["cameras"] < default["of"]:
        failures.append(f"{default['of'] - default['cameras']} cameras not calibrated: {row['uncalibrated']}")
    if default["max_rotation_deg"] > target_deg or default["max_translation_mm"] > target_mm:
        failures.append(f"worst camera {default['max_rotation_deg']:.3f} deg / {default['max_translation_mm']:.2f} mm "
                        f"(target {target_deg} / {target_mm})")
    if (default["max_rotation_deg"] > NOT_WORSE_SLACK * rigid["max_rotation_deg"]
            or default["max_translation_mm"] > NOT_WORSE_SLACK * rigid["max_translation_mm"]):
        failures.append(f"worse than rigid + scale ({rigid['max_rotation_deg']:.3f} deg / "
                        f"{rigid['max_translation_mm']:.2f} mm)")
    if row["default_verdicts"]["bad_called_ok"]:
        failures.append(f"truly bad cameras called ok: {row['default_verdicts']['bad_called_ok']}")
    ratio = row["time"].get("ratio")
    if row["time"]["fresh"] and ratio is not None and ratio > TIME_RATIO_TARGET:
        failures.append(f"calibration took {ratio:.2f}x the decoding (target {TIME_RATIO_TARGET}x)")
    assert not failures, f"{row['row']} seed {seed}: " + "; ".join(failures)

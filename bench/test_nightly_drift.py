"""Nightly drift on the virtual booth: a quiet night's apparent drift per camera with its
uncertainty, and the smallest knock that is reliably found (issue 15).

Two booths, each calibrated once with the default method from its rendered set: ``quick`` (the
tests' booth, parked at ``h01-c1``: every camera sees three faces) and ``partial_views`` at quick
size (parked level with the middle row, ``h05-c1``: it sees two faces). Quiet nights render the
parked cube again with fresh noise; a knock re-renders one camera after moving it by a translation
(mm, in a random direction) or a rotation (deg, about a random axis through the camera), the
others' views of that night kept. For each size, every camera is knocked in ``DIRECTIONS`` random
directions; a knock is found when the nightly rule flags exactly that camera. Two rules: the
service's defaults (beyond 5 mm / 0.5 deg at the cube and significant) and significance alone
with 1 mm / 0.1 deg thresholds. Results: ``bench/results/nightly_drift.md`` (and ``.json``).

Run: ``.venv/bin/python -m pytest bench/test_nightly_drift.py -m bench -s`` (a few minutes per
booth; ``BENCH_SETS_DIR`` reuses ``quick`` and ``partial_views_quick`` sets there).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.conftest import QUICK_SEED, RESULTS, REUSE_SETS_ENV, record
from bench.test_accuracy import machine
from calibration.drift import CameraDrift, DriftParams, moved_cameras
from calibration.features import observe_cube
from calibration.observation import CubeObservation
from calibration.transforms import make_transform
from cameras.synth import booth_config_for, synthesize
from cameras.virtual_booth import VirtualBooth, build_booth, load_scenario, render_recording
from service.extrinsics_document import ExtrinsicsDocument, document_from_result
from service.nightly import corrected, measure_drift
from service.pipeline import booth_feature_params, run_calibration

pytestmark = pytest.mark.bench

QUIET_NIGHTS = 6
DIRECTIONS = 2
TRANSLATIONS_MM = (0.5, 1.0, 2.0, 3.0, 5.0)
ROTATIONS_DEG = (0.05, 0.1, 0.2, 0.3, 0.5)
RELIABLE = 0.95  # a size is reliably found when this share of its knocks are
SERVICE_RULE = (5.0, 0.5)  # the service's default thresholds (mm, deg at the cube)
SENSITIVE_RULE = (1.0, 0.1)
PARTIAL_SEED = 5
PARTIAL_SCENARIO = {
    "base": "partial_views", "name": "partial_views_quick", "frames_per_position": 1,
    "depth": {"width": 424, "height": 240}, "color": {"width": 424, "height": 240},
    "noise": {"hole_blob_px": 5.0}, "cube": {"captures_per_height": 2},
}
BOOTHS = {"quick": ("quick", QUICK_SEED, "h01-c1"), "partial_views_quick": (None, PARTIAL_SEED, "h05-c1")}


@dataclass
class Booth:
    name: str
    booth: VirtualBooth
    document: ExtrinsicsDocument
    intrinsics: dict
    parked: str


def _calibrated(name: str, tmp: Path) -> Booth:
    scenario_name, seed, parked = BOOTHS[name]
    scenario: str | Path
    if scenario_name is None:
        scenario = tmp / f"{name}.json"
        scenario.write_text(json.dumps(PARTIAL_SCENARIO), encoding="utf-8")
    else:
        scenario = scenario_name
    reused = Path(os.environ[REUSE_SETS_ENV]) / name if os.environ.get(REUSE_SETS_ENV) else None
    root = reused if reused is not None and (reused / "booth.toml").is_file() else tmp / name
    if not (root / "booth.toml").is_file():
        synthesize(root, scenario=str(scenario), seed=seed)
    run = run_calibration(root)
    return Booth(name, build_booth(load_scenario(scenario), seed), document_from_result(run.result, {}),
                 run.depth_intrinsics, parked)


def _view(booth: Booth, scene: VirtualBooth, index: int, night: int) -> CubeObservation | None:
    serial = booth.booth.cameras[index].serial
    recording = render_recording(scene, serial, booth.parked, np.random.default_rng([7, index, night]))
    params = booth_feature_params(booth_config_for(booth.booth))
    result = observe_cube(recording.frames(), f"night-{night}", params=params)
    return result if isinstance(result, CubeObservation) else None


def _night(booth: Booth, night: int) -> dict[str, CubeObservation]:
    views = {c.serial: _view(booth, booth.booth, i, night) for i, c in enumerate(booth.booth.cameras)}
    return {s: v for s, v in views.items() if v is not None}


def _drift(booth: Booth, views: dict[str, CubeObservation]) -> dict[str, CameraDrift]:
    parked = corrected(list(views.values()), booth.document, booth.intrinsics)
    return measure_drift(parked, booth.document, [c.serial for c in booth.booth.cameras])


def _knock(kind: str, size: float, rng: np.random.Generator) -> np.ndarray:
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    if kind == "translation":
        return make_transform(np.eye(3), direction * size / 1000)
    return make_transform(Rotation.from_rotvec(direction * np.radians(size)).as_matrix(), np.zeros(3))


def _measure(booth: Booth) -> dict:
    serials = [c.serial for c in booth.booth.cameras]
    nights = [_night(booth, night) for night in range(QUIET_NIGHTS)]
    quiet = [_drift(booth, views) for views in nights]
    cameras = {}
    for serial in serials:
        rows = [d[serial] for d in quiet if d[serial].measured]
        cameras[serial] = {
            "faces": max((d.faces for d in rows), default=0),
            "nights": len(rows),
            "max_mm": max((d.mm for d in rows), default=None), "max_deg": max((d.deg for d in rows), default=None),
            "sigma_mm": float(np.median([d.sigma_mm for d in rows])) if rows else None,
            "sigma_deg": float(np.median([d.sigma_deg for d in rows])) if rows else None,
            "max_significance": max((d.significance for d in rows), default=None),
        }
    false_alarms = {f"{rule[0]:g} mm / {rule[1]:g} deg": sum(len(moved_cameras(d, *rule)) for d in quiet)
                    for rule in (SERVICE_RULE, SENSITIVE_RULE)}
    rng = np.random.default_rng(11)
    found: dict[str, dict[str, list[bool]]] = {}
    for kind, sizes in (("translation", TRANSLATIONS_MM), ("rotation", ROTATIONS_DEG)):
        for size in sizes:
            for index, serial in enumerate(serials):
                for trial in range(DIRECTIONS):
                    night = trial % QUIET_NIGHTS
                    moved = booth.booth.with_camera_moved(serial, _knock(kind, size, rng))
                    views = dict(nights[night])
                    view = _view(booth, moved, index, night)
                    if view is None:
                        views.pop(serial, None)
                    else:
                        views[serial] = view
                    drift = _drift(booth, views)
                    for rule in (SERVICE_RULE, SENSITIVE_RULE):
                        key = f"{kind} {size:g} @ {rule[0]:g} mm / {rule[1]:g} deg"
                        found.setdefault(key, {}).setdefault(serial, []).append(
                            moved_cameras(drift, *rule) == [serial])
    rates = {key: float(np.mean([hit for hits in by.values() for hit in hits])) for key, by in found.items()}
    worst_camera = {key: float(min(np.mean(hits) for hits in by.values())) for key, by in found.items()}
    smallest = {}
    for kind, sizes in (("translation", TRANSLATIONS_MM), ("rotation", ROTATIONS_DEG)):
        for rule in (SERVICE_RULE, SENSITIVE_RULE):
            label = f"{rule[0]:g} mm / {rule[1]:g} deg"
            reliable = [s for s in sizes if rates[f"{kind} {s:g} @ {label}"] >= RELIABLE]
            smallest[f"{kind} @ {label}"] = min(reliable) if reliable else None
    return {"booth": booth.name, "parked": booth.parked, "quiet_nights": QUIET_NIGHTS, "cameras": cameras,
            "false_alarms": false_alarms, "found_rate": rates, "worst_camera_rate": worst_camera,
            "smallest_reliable": smallest, "significance": DriftParams().significance, "machine": machine()}


def _markdown(results: list[dict]) -> str:
    lines = ["# Nightly drift (issue 15)", "",
             "A quiet night's apparent drift per camera (max over the nights, at the cube) against its 1-sigma, "
             "and the share of knocks found by the service's rule (beyond 5 mm / 0.5 deg and significant) and by "
             "significance with 1 mm / 0.1 deg thresholds. See bench/test_nightly_drift.py.", ""]
    for result in results:
        lines += [f"## {result['booth']} (parked at {result['parked']}, {result['quiet_nights']} quiet nights)", "",
                  "| camera | faces | nights | max mm | sigma mm | max deg | sigma deg | max significance |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for serial, camera in result["cameras"].items():
            values = [camera[k] for k in ("max_mm", "sigma_mm", "max_deg", "sigma_deg", "max_significance")]
            text = " | ".join("-" if v is None else f"{v:.3f}" for v in values)
            lines.append(f"| {serial} | {camera['faces']} | {camera['nights']} | {text} |")
        lines += ["", f"False alarms on quiet nights (camera-nights): {result['false_alarms']}", "",
                  "| knock | found (all cameras) | worst camera |", "| --- | --- | --- |"]
        for key, rate in result["found_rate"].items():
            lines.append(f"| {key} | {rate:.2f} | {result['worst_camera_rate'][key]:.2f} |")
        lines += ["", f"Smallest knock found at least {RELIABLE:.0%} of the time: {result['smallest_reliable']}", "",
                  f"Measured on: {result['machine']}", ""]
    return "\n".join(lines)


@pytest.mark.timeout(3 * 3600)
def test_nightly_drift(tmp_path: Path) -> None:
    results = [_measure(_calibrated(name, tmp_path)) for name in BOOTHS]
    record("nightly_drift", {"booths": results})
    (RESULTS / "nightly_drift.md").write_text(_markdown(results), encoding="utf-8")
    for result in results:
        assert all(camera["nights"] == QUIET_NIGHTS for camera in result["cameras"].values())  # every camera checked
        assert result["false_alarms"][f"{SERVICE_RULE[0]:g} mm / {SERVICE_RULE[1]:g} deg"] == 0

"""Model selection: the robust global fit with outlier rejection, held-out checks, and the choice of depth fields."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.metrics import M_TO_MM
from calibration.observation import CubeObservation
from calibration.refinement.params import DEFAULT_PARAMS, RefinementParams
from calibration.refinement.problem import CameraState, build_problem
from calibration.refinement.solver import Solution, solve
from calibration.result import CalibrationResult
from calibration.scene_planes import PLANE_POINTS_MIN
from calibration.stopwatch import Stopwatch
from calibration.transforms import rotation_angle_deg, translation_distance_m
from calibration.uncertainty import FoldModel, HeldOutError, ModelSpread, clearly_better, holdout_check, holdout_folds


@dataclass(frozen=True, slots=True, eq=False)
class GlobalFit:
    """One robust global fit: the final ``solution`` and the observations dropped as ``outliers``
    with their RMS residual in metres after the first solve."""

    solution: Solution
    outliers: tuple[tuple[CubeObservation, float], ...]

    @property
    def inliers(self) -> tuple[CubeObservation, ...]:
        """The observations the final solve used."""
        return self.solution.problem.observations


def fit_global(
    observations: Sequence[CubeObservation],
    cameras: Mapping[str, CameraState],
    cube_poses: Mapping[str, np.ndarray],
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    field_cameras: frozenset[str] | None = None,
    reject_outliers: bool = True,
) -> GlobalFit:
    """Solve, drop observations far off (see ``RefinementParams``), and solve once more from there."""
    problem = build_problem(observations, cameras, cube_poses, symmetries, reference, params, intrinsics, field_cameras)
    solution = solve(problem, params)
    if not reject_outliers or not problem.observations:
        return GlobalFit(solution, ())
    rms = solution.observation_rms_m()
    limit = max(params.outlier_factor * float(np.median(rms)), params.outlier_floor_m)
    bad = rms > limit
    if not bad.any():
        return GlobalFit(solution, ())
    kept = [o for o, drop in zip(problem.observations, bad, strict=True) if not drop]
    outliers = tuple((o, float(r)) for o, r, drop in zip(problem.observations, rms, bad, strict=True) if drop)
    # Warm start from the first solve: poses, scales and fields are already close.
    problem = build_problem(
        kept, solution.cameras, solution.cube_poses, symmetries, reference, params, intrinsics, field_cameras
    )
    return GlobalFit(solve(problem, params), outliers)


def _fold_solver(
    fit: GlobalFit,
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None,
    field_cameras: frozenset[str] | None,
) -> Callable[[Sequence[CubeObservation]], FoldModel]:
    """Re-solve a fit on a subset of its inliers (warm start, no second outlier pass)."""
    solution = fit.solution

    def solve_subset(subset: Sequence[CubeObservation]) -> FoldModel:
        problem = build_problem(
            subset, solution.cameras, solution.cube_poses, symmetries, reference, params, intrinsics, field_cameras
        )
        solved = solve(problem, params)
        return FoldModel(
            {s: c.T_reference_from_camera for s, c in solved.cameras.items()},
            {s: c.correction for s, c in solved.cameras.items()},
        )

    return solve_subset


def _holdout(
    fit: GlobalFit,
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None,
    field_cameras: frozenset[str] | None = None,
) -> dict[str, HeldOutError]:
    poses = fit.solution.cube_poses
    centres = {position: poses[position][:3, 3] for position in fit.solution.problem.positions if position in poses}
    folds = holdout_folds(centres, params.holdout_folds)
    # The same share of plane points as of face points keeps the two in the full solve's balance.
    share = params.holdout_points_per_face / params.max_points_per_face
    fold_params = replace(
        params,
        max_points_per_face=params.holdout_points_per_face,
        max_points_per_plane=max(PLANE_POINTS_MIN, round(params.max_points_per_plane * share)),
    )
    solver = _fold_solver(fit, symmetries, reference, fold_params, intrinsics, field_cameras)
    return holdout_check(fit.inliers, symmetries, folds, solver, intrinsics)


def _field_choice(
    rigid: Mapping[str, HeldOutError],
    with_field: Mapping[str, HeldOutError],
    candidates: Sequence[str],
    tolerance_mm: float,
) -> frozenset[str]:
    """Cameras whose held-out error (``HeldOutError.combined_mm``) is lower with their field than
    without, within ``tolerance_mm``; no held-out evidence keeps the simpler model."""
    keep = set()
    for serial in candidates:
        field_error, rigid_error = with_field.get(serial), rigid.get(serial)
        if field_error is None or rigid_error is None or field_error.count == 0 or rigid_error.count == 0:
            continue
        if field_error.combined_mm <= rigid_error.combined_mm + tolerance_mm:
            keep.add(serial)
    return frozenset(keep)


@dataclass(frozen=True, slots=True, eq=False)
class GlobalRefinement:
    """What :func:`refine_global_details` did: the chosen ``fit``, the cameras whose field was kept,
    held-out errors per camera of the rigid-and-scale model, of the model with every eligible field,
    and of the chosen one; ``model_spread``: per camera whose held-out positions do not clearly
    prefer the chosen model, how far the other model puts it; ``timings_s``: seconds in
    "global_refinement" and "holdout" (empty without a clock)."""

    fit: GlobalFit
    field_cameras: frozenset[str]
    heldout_rigid: dict[str, HeldOutError]
    heldout_field: dict[str, HeldOutError]
    heldout: dict[str, HeldOutError]
    timings_s: dict[str, float] = field(default_factory=dict)
    model_spread: dict[str, ModelSpread] = field(default_factory=dict)


def _model_spread(
    chosen: GlobalFit,
    field_cameras: frozenset[str],
    rigid: GlobalFit,
    with_fields: GlobalFit,
    heldout_rigid: Mapping[str, HeldOutError],
    heldout_field: Mapping[str, HeldOutError],
    candidates: frozenset[str],
) -> dict[str, ModelSpread]:
    """Per field candidate whose held-out errors do not clearly prefer the chosen model over the
    other: the distance between the poses the two models give it. The held-out check cannot see a
    pose error that cancels a depth error everywhere the cube went (a tilt on a camera looking level
    at it), so where it cannot choose, the two answers' spread is how well the camera is known."""
    spread = {}
    for serial in sorted(candidates):
        pose = chosen.solution.cameras.get(serial)
        kept = serial in field_cameras
        other = (rigid if kept else with_fields).solution.cameras.get(serial)
        mine, theirs = (heldout_field if kept else heldout_rigid).get(serial), \
            (heldout_rigid if kept else heldout_field).get(serial)
        if pose is None or other is None or mine is None or theirs is None or clearly_better(mine, theirs):
            continue
        spread[serial] = ModelSpread(
            rotation_angle_deg(pose.T_reference_from_camera, other.T_reference_from_camera),
            translation_distance_m(pose.T_reference_from_camera, other.T_reference_from_camera) * M_TO_MM,
        )
    return spread


def can_refine(initial: CalibrationResult) -> bool:
    """True when the graph solution placed the reference camera, which the global solve holds fixed."""
    return any(camera.serial == initial.reference_camera for camera in initial.cameras)


def refine_global_details(
    observations: Sequence[CubeObservation],
    initial: CalibrationResult,
    params: RefinementParams = DEFAULT_PARAMS,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    clock: Callable[[], float] | None = None,
) -> GlobalRefinement:
    """The global solve with model selection on held-out positions (see the ``calibration.refinement`` docstring).

    Raises ``CalibrationError`` when ``initial`` did not place the reference camera (see
    :func:`can_refine`). ``clock`` (seconds, e.g. ``time.perf_counter``) turns on stage timings.
    """
    if not can_refine(initial):
        raise CalibrationError(f"the graph solution did not place the reference camera {initial.reference_camera}")
    timer = Stopwatch(clock)
    cameras = {c.serial: CameraState(c.T_reference_from_camera, DepthCorrection(1.0)) for c in initial.cameras}
    cube_poses = {pose.position: pose.T_reference_from_cube for pose in initial.cube_poses}
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    reference = initial.reference_camera
    known_outliers = {(o.serial, o.position) for o in initial.outliers}
    usable = [o for o in observations if (o.serial, o.position) not in known_outliers]
    rigid_params = replace(params, depth_self_calibration=False)
    rigid = fit_global(usable, cameras, cube_poses, symmetries, reference, rigid_params, intrinsics)
    timer.lap("global_refinement")
    folds = params.holdout_folds
    heldout_rigid = _holdout(rigid, symmetries, reference, rigid_params, intrinsics) if folds else {}
    timer.lap("holdout")
    if not params.depth_self_calibration:
        return GlobalRefinement(rigid, frozenset(), heldout_rigid, {}, heldout_rigid, timer.timings_s)
    start = rigid.solution
    with_fields = fit_global(rigid.inliers, start.cameras, start.cube_poses, symmetries, reference, params, intrinsics)
    with_fields = GlobalFit(with_fields.solution, rigid.outliers + with_fields.outliers)
    timer.lap("global_refinement")
    problem = with_fields.solution.problem
    candidates = frozenset(s for s, free in zip(problem.serials, problem.field_free, strict=True) if free)
    if not folds:
        return GlobalRefinement(with_fields, candidates, {}, {}, {}, timer.timings_s)
    heldout_field = _holdout(with_fields, symmetries, reference, params, intrinsics)
    timer.lap("holdout")
    chosen = _field_choice(heldout_rigid, heldout_field, sorted(candidates), params.field_tolerance_mm)
    heldout = {s: heldout_field[s] if s in chosen else heldout_rigid[s] for s in heldout_rigid}
    fit = with_fields
    if chosen != candidates:
        final = with_fields.solution
        refit = fit_global(
            with_fields.inliers, final.cameras, final.cube_poses, symmetries, reference, params, intrinsics, chosen,
            False,
        )
        timer.lap("global_refinement")
        fit = GlobalFit(refit.solution, with_fields.outliers)
    spread = _model_spread(fit, chosen, rigid, with_fields, heldout_rigid, heldout_field, candidates)
    return GlobalRefinement(fit, chosen, heldout_rigid, heldout_field, heldout, timer.timings_s, spread)

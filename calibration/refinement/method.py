"""The global method end to end: refine from the graph solution and assemble the ``CalibrationResult``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from calibration.camera_model import Intrinsics
from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import correct_observations
from calibration.metrics import M_TO_MM, camera_residuals, reconstruct_positions, table1_from_reconstructions
from calibration.observation import CubeObservation
from calibration.refinement.params import DEFAULT_PARAMS, RefinementParams
from calibration.refinement.selection import GlobalRefinement, can_refine, refine_global_details
from calibration.refinement.solver import Solution
from calibration.result import CalibrationResult, CubePose, OutlierObservation, UncalibratedCamera
from calibration.uncertainty import PoseUncertainty, verdict

METHOD = "global"
OUTLIER_PREFIX = "global solve"  # how the reasons of the observations this method drops begin


def refine_global(
    observations: Sequence[CubeObservation],
    initial: CalibrationResult,
    rows: Sequence[Sequence[str]],
    params: RefinementParams = DEFAULT_PARAMS,
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> CalibrationResult:
    """Calibrate with the global method, starting from the graph solution ``initial``.

    ``observations``: the same cube fits ``initial`` was computed from (camera frames, metres);
    ``rows``: serials per row, top row first; ``intrinsics``: serial -> depth intrinsics, needed for
    the depth fields (without, a camera gets only a scale). Returns a ``CalibrationResult`` with
    method ``"global"``: refined transforms, per-camera depth correction, 1-sigma uncertainty,
    held-out error and verdict; Table 1 from the depth-corrected observations.
    """
    if not can_refine(initial):
        return replace(initial, method=METHOD)  # nothing to refine: every camera is already uncalibrated
    details = refine_global_details(observations, initial, params, intrinsics)
    return assemble_result(initial, details, rows, intrinsics)


def assemble_result(
    initial: CalibrationResult,
    details: GlobalRefinement,
    rows: Sequence[Sequence[str]],
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> CalibrationResult:
    """The ``CalibrationResult`` of a global refinement (see :func:`refine_global`)."""
    solution = details.fit.solution
    symmetries = {(s.serial, s.position): s.index for s in initial.symmetries}
    corrections = {serial: state.correction for serial, state in solution.cameras.items()}
    transforms = {serial: state.T_reference_from_camera for serial, state in solution.cameras.items()}
    corrected = correct_observations(details.fit.inliers, corrections, intrinsics)
    order = [initial.reference_camera, *(s for row in rows for s in row if s != initial.reference_camera)]
    reconstructions = reconstruct_positions(corrected, transforms, order)
    uncertainty = solution.uncertainty()
    cameras, uncalibrated = [], list(initial.uncalibrated)
    for camera in initial.cameras:
        if camera.serial not in solution.cameras:
            reason = "none of its observations was left for the global solve (all were outliers)"
            uncalibrated.append(UncalibratedCamera(camera.serial, camera.row, camera.col, reason))
            continue
        residual_mm, residual_deg = camera_residuals(camera.serial, reconstructions)
        positions = tuple(r.position for r in reconstructions if camera.serial in r.serials and len(r.serials) > 1)
        heldout = details.heldout.get(camera.serial)
        pose_sigma = uncertainty.get(camera.serial, PoseUncertainty(0.0, 0.0))
        rating, reason = verdict(camera.serial == initial.reference_camera, len(positions), pose_sigma, heldout,
                                 details.model_spread.get(camera.serial))
        correction = corrections[camera.serial]
        cameras.append(
            replace(
                camera,
                T_reference_from_camera=transforms[camera.serial],
                depth_scale=camera.depth_scale,
                residual_mm=residual_mm,
                residual_deg=residual_deg,
                observations=len(positions),
                positions=positions,
                depth_correction=correction,
                uncertainty_deg=pose_sigma.rotation_deg,
                uncertainty_mm=pose_sigma.translation_mm,
                heldout_mm=heldout.heldout_mm if heldout else None,
                heldout_deg=heldout.heldout_deg if heldout else None,
                predicted_mm=heldout.predicted_mm if heldout else None,
                predicted_deg=heldout.predicted_deg if heldout else None,
                verdict=rating,
                verdict_reason=reason,
            )
        )
    outliers = [*initial.outliers, *(_outlier(o, rms, solution, symmetries) for o, rms in details.fit.outliers)]
    members = {r.position: r.serials for r in reconstructions}
    return replace(
        initial,
        method=METHOD,
        cameras=tuple(cameras),
        uncalibrated=tuple(uncalibrated),
        outliers=tuple(outliers),
        metrics=table1_from_reconstructions(reconstructions, rows),
        cube_poses=tuple(
            CubePose(position, pose, members.get(position, ())) for position, pose in solution.cube_poses.items()
        ),
        scene_planes=solution.shared_planes(),
        rejected_planes=solution.problem.rejected_planes,
    )


def _outlier(
    observation: CubeObservation, rms_m: float, solution: Solution, symmetries: Mapping[tuple[str, str], int]
) -> OutlierObservation:
    """An observation the global solve dropped, with its cube's distance and angle to the solved cube."""
    reason = f"{OUTLIER_PREFIX}: RMS residual {rms_m * M_TO_MM:.1f} mm, far above the other observations'"
    camera = solution.cameras.get(observation.serial)
    cube = solution.cube_poses.get(observation.position)
    if camera is None or cube is None:
        return OutlierObservation(observation.serial, observation.position, reason, float("nan"), float("nan"))
    symmetry = np.eye(4)
    symmetry[:3, :3] = cube_rotations()[symmetries[(observation.serial, observation.position)]]
    own = camera.T_reference_from_camera @ observation.camera_from_cube @ symmetry
    distance_mm = float(np.linalg.norm(own[:3, 3] - cube[:3, 3]) * M_TO_MM)
    angle_deg = float(np.degrees(np.arccos(np.clip((np.trace(own[:3, :3].T @ cube[:3, :3]) - 1) / 2, -1.0, 1.0))))
    return OutlierObservation(observation.serial, observation.position, reason, distance_mm, angle_deg)

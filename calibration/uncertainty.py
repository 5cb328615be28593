"""How well each camera is known: 1-sigma pose uncertainty from the Jacobian, a held-out check, a verdict.

The Jacobian's uncertainty assumes the model is right and the point errors independent; neither
holds for real depth (a smooth error passes for a camera rotation and hardly raises the residuals,
DESIGN.md section 6), so it is an optimistic floor. The verdict therefore rests on held-out
positions: the positions are split into folds, each fold is left out in turn, the booth is solved
without it, and at each held-out position every camera's own cube (fitted from its own corrected
points) is compared with the cube the other cameras see there. A camera whose calibration is off
puts its cube elsewhere than the others, whatever its residuals say.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import spmatrix
from scipy.spatial.transform import Rotation

from calibration.camera_model import Intrinsics
from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import DepthCorrection, correct_observations
from calibration.metrics import M_TO_MM
from calibration.observation import CubeObservation

VERDICTS = ("ok", "weak", "failed")
UNCHECKED = "unchecked"  # the verdict of a method that does not check (the paper's)
# Held-out error (cube centre distance RMS) beyond which a camera's calibration is suspect / wrong.
# A good camera shows ~0.5-1.5 mm: its own single-view cube fit is part of the comparison.
WEAK_HELDOUT_MM = 3.0
FAILED_HELDOUT_MM = 10.0  # the paper's own intra-row RANSAC threshold
WEAK_HELDOUT_DEG = 0.3
FAILED_HELDOUT_DEG = 1.0  # the paper's own intra-row RANSAC threshold
# Formal 1-sigma beyond which the data hardly constrain the pose (a camera seen at few positions):
# the accuracy issue 5 asks of the global method on the standard booth.
WEAK_UNCERTAINTY_DEG = 0.1
WEAK_UNCERTAINTY_MM = 1.5
MIN_POSITIONS = 4  # fewer shared positions than this: too little to trust, even if consistent
MIN_HELDOUT = 2  # held-out comparisons needed before the held-out error means anything
HELDOUT_LEVER_M = 1.0  # a body in the booth reaches about this far from the cube's positions


@dataclass(frozen=True, slots=True)
class PoseUncertainty:
    """1-sigma pose uncertainty of one camera: rotation (deg) and translation (mm), as the RMS
    length of the error vector (square root of the covariance block's trace)."""

    rotation_deg: float
    translation_mm: float


def pose_uncertainty(
    normal: np.ndarray,
    rows: int,
    variables: spmatrix | np.ndarray,
    cost: float,
    columns: Mapping[str, np.ndarray],
) -> dict[str, PoseUncertainty]:
    """Per-camera pose uncertainty from a least-squares solution.

    ``normal`` (n, n): ``J^T J`` of the (robust-loss-modified) Jacobian J (``rows``, n) at the
    solution with respect to the solver's variables ``z``; ``variables`` (n, n): ``B`` in
    ``x = x0 + B z``; ``cost``: half the (robust) sum of squares; ``columns``: serial -> the 6
    columns of ``x`` holding that camera's rotation vector (rad) and translation (m). The
    covariance is ``sigma^2 B (J^T J)^-1 B^T`` with ``sigma^2 = 2 cost / (rows - n)``.
    """
    variance = 2.0 * cost / max(rows - len(normal), 1)
    basis = variables.toarray() if isinstance(variables, spmatrix) else np.asarray(variables)
    covariance = variance * basis @ np.linalg.pinv(normal, hermitian=True) @ basis.T
    result = {}
    for serial, block in columns.items():
        rotation, translation = block[:3], block[3:]
        result[serial] = PoseUncertainty(
            rotation_deg=float(np.degrees(np.sqrt(np.trace(covariance[np.ix_(rotation, rotation)])))),
            translation_mm=float(np.sqrt(np.trace(covariance[np.ix_(translation, translation)])) * M_TO_MM),
        )
    return result


@dataclass(frozen=True, slots=True, eq=False)
class FoldModel:
    """A booth solved without some positions: ``transforms`` serial -> ``T_reference_from_camera``
    (4, 4) and ``corrections`` serial -> depth correction."""

    transforms: Mapping[str, np.ndarray]
    corrections: Mapping[str, DepthCorrection]


@dataclass(frozen=True, slots=True)
class HeldOutError:
    """One camera's held-out error: RMS over ``count`` held-out observations of the distance (mm)
    between its cube's centre and the other cameras' mean, and of the angle (deg) between their
    rotations; None without a comparison."""

    serial: str
    heldout_mm: float | None
    heldout_deg: float | None
    count: int

    @property
    def combined_mm(self) -> float:
        """One figure for comparing models: the centre error plus the rotation error's effect at
        ``HELDOUT_LEVER_M`` (the cube's centre hardly moves with a camera rotation, since the solve
        placed the camera to agree there; a rotation shows across the rest of the body). inf
        without a comparison."""
        if self.heldout_mm is None or self.heldout_deg is None:
            return float("inf")
        return self.heldout_mm + HELDOUT_LEVER_M * np.radians(self.heldout_deg) * M_TO_MM


def holdout_folds(positions: Sequence[str], folds: int) -> list[tuple[str, ...]]:
    """Positions split into ``folds`` interleaved folds (every ``folds``-th position in sorted order).

    Position names sort by height first, so each fold holds captures from every height.
    """
    ordered = sorted(positions)
    count = min(folds, len(ordered))
    return [tuple(ordered[f::count]) for f in range(count)] if count > 1 else []


def _cube_poses(
    observations: Sequence[CubeObservation], model: FoldModel, symmetries: Mapping[tuple[str, str], int]
) -> dict[str, list[tuple[str, np.ndarray]]]:
    """Each camera's cube pose (4, 4) in the reference frame and common labelling, per position."""
    by_position: dict[str, list[tuple[str, np.ndarray]]] = {}
    for observation in observations:
        symmetry = np.eye(4)
        symmetry[:3, :3] = cube_rotations()[symmetries[(observation.serial, observation.position)]]
        pose = model.transforms[observation.serial] @ observation.camera_from_cube @ symmetry
        by_position.setdefault(observation.position, []).append((observation.serial, pose))
    return by_position


def prediction_errors(poses: Sequence[tuple[str, np.ndarray]]) -> list[tuple[str, float, float]]:
    """Per camera at one position: distance (m) and angle (rad) from its cube to the others' mean."""
    errors = []
    for i, (serial, pose) in enumerate(poses):
        others = np.array([p for j, (_, p) in enumerate(poses) if j != i])
        if len(others) == 0:
            continue
        predicted = Rotation.from_matrix(others[:, :3, :3]).mean()
        angle = (predicted.inv() * Rotation.from_matrix(pose[:3, :3])).magnitude()
        errors.append((serial, float(np.linalg.norm(pose[:3, 3] - others[:, :3, 3].mean(axis=0))), float(angle)))
    return errors


def holdout_check(
    observations: Sequence[CubeObservation],
    symmetries: Mapping[tuple[str, str], int],
    folds: Sequence[Sequence[str]],
    solve: Callable[[Sequence[CubeObservation]], FoldModel],
    intrinsics: Mapping[str, Intrinsics] | None = None,
) -> dict[str, HeldOutError]:
    """Leave each fold of positions out, solve without it, predict it; held-out error per camera.

    ``solve`` maps the training observations to a :class:`FoldModel`. At each held-out position,
    every camera's observation is depth-corrected with the fold's model and its cube refitted; its
    error is its cube's distance and angle to the mean of the other cameras' cubes there.
    ``symmetries``: ``(serial, position)`` -> symmetry index. Cameras never compared are absent.
    """
    samples: dict[str, list[tuple[float, float]]] = {}
    for fold in folds:
        held = set(fold)
        model = solve([o for o in observations if o.position not in held])
        test = [
            o
            for o in observations
            if o.position in held and o.serial in model.transforms and (o.serial, o.position) in symmetries
        ]
        corrected = correct_observations(test, model.corrections, intrinsics)
        for poses in _cube_poses(corrected, model, symmetries).values():
            for serial, distance, angle in prediction_errors(poses):
                samples.setdefault(serial, []).append((distance, angle))
    result = {}
    for serial, values in samples.items():
        distances, angles = np.array(values).T
        result[serial] = HeldOutError(
            serial=serial,
            heldout_mm=float(np.sqrt(np.mean(distances**2)) * M_TO_MM),
            heldout_deg=float(np.degrees(np.sqrt(np.mean(angles**2)))),
            count=len(values),
        )
    return result


def verdict(
    is_reference: bool, positions: int, uncertainty: PoseUncertainty, heldout: HeldOutError | None
) -> tuple[str, str]:
    """``("ok" | "weak" | "failed", reason)`` for one calibrated camera (thresholds above).

    ``positions``: how many positions it shared with other cameras; ``uncertainty``: its formal
    1-sigma (zero for the reference); ``heldout``: its held-out error, None if never checked.
    """
    if heldout is None or heldout.heldout_mm is None or heldout.heldout_deg is None or heldout.count < MIN_HELDOUT:
        return "weak", "too few held-out comparisons to check this camera (it shares few positions with others)"
    measured = f"held-out error {heldout.heldout_mm:.2f} mm / {heldout.heldout_deg:.3f} deg over {heldout.count}"
    if heldout.heldout_mm > FAILED_HELDOUT_MM or heldout.heldout_deg > FAILED_HELDOUT_DEG:
        return (
            "failed",
            f"{measured} positions: its cube lands far from the other cameras' (limit "
            f"{FAILED_HELDOUT_MM:.0f} mm / {FAILED_HELDOUT_DEG:.1f} deg); check its mount and recordings",
        )
    if heldout.heldout_mm > WEAK_HELDOUT_MM or heldout.heldout_deg > WEAK_HELDOUT_DEG:
        return "weak", f"{measured} positions (ok below {WEAK_HELDOUT_MM:.0f} mm / {WEAK_HELDOUT_DEG:.1f} deg)"
    if positions < MIN_POSITIONS:
        return "weak", f"{measured} positions, but it shared only {positions} positions (want {MIN_POSITIONS})"
    if not is_reference and (
        uncertainty.rotation_deg > WEAK_UNCERTAINTY_DEG or uncertainty.translation_mm > WEAK_UNCERTAINTY_MM
    ):
        return "weak", (
            f"{measured} positions, but the data hardly constrain its pose (1-sigma "
            f"{uncertainty.rotation_deg:.3f} deg / {uncertainty.translation_mm:.2f} mm)"
        )
    return "ok", f"{measured} positions"

"""How well each camera is known: 1-sigma pose uncertainty from the Jacobian, a held-out check, a verdict.

The Jacobian's uncertainty assumes the model is right and the point errors independent; neither
holds for real depth (a smooth error passes for a camera rotation and hardly raises the residuals,
DESIGN.md section 6), so it is an optimistic floor. The verdict therefore rests on held-out
places: the cube positions are split into contiguous regions along the direction they spread most
(in a booth: height), each region is left out in turn, the booth is solved without it, and at each
held-out position every camera's own cube (fitted from its own corrected points) is compared with
the cube the other cameras see there. A camera whose calibration is off puts its cube elsewhere
than the others, whatever its residuals say; and a pose error that cancels a depth error where the
solve saw the cube stops cancelling in a region it did not see.

Two figures come out per camera. Consistency: the RMS disagreement at held-out positions. Predicted
accuracy: the camera pose error the disagreements imply (their systematic part, carried to the
camera's centre, with its 2-sigma sampling bound). "ok" means the prediction is within the product's
target; and where two depth models fit the held-out positions equally well (a pose error that cancels
a depth error everywhere the cube went is invisible to the check), that they agree that well too.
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
# The product's accuracy target (README): a camera is "ok" only when the held-out evidence puts it
# within these, both as consistency and as predicted pose accuracy.
TARGET_MM = 1.5
TARGET_DEG = 0.1
# Beyond these the calibration is wrong, not merely unproven: the paper's own intra-row RANSAC threshold.
FAILED_HELDOUT_MM = 10.0
FAILED_HELDOUT_DEG = 1.0
BOUND_SIGMAS = 2.0  # the predicted accuracy includes this many standard errors of its sampling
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
    """One camera's held-out error over ``count`` held-out observations.

    Consistency: ``heldout_mm`` / ``heldout_deg``, the RMS distance (mm) between its cube's centre
    and the other cameras' mean, and the RMS angle (deg) between their rotations. Predicted accuracy:
    ``predicted_mm`` / ``predicted_deg``, the error of the camera's pose (its centre, mm; its rotation,
    deg) that the disagreements imply: their mean, plus ``BOUND_SIGMAS`` standard errors. None
    without a comparison.
    """

    serial: str
    heldout_mm: float | None
    heldout_deg: float | None
    count: int
    predicted_mm: float | None = None
    predicted_deg: float | None = None

    @property
    def combined_mm(self) -> float:
        """One figure for comparing models: the centre error plus the rotation error's effect at
        ``HELDOUT_LEVER_M`` (the cube's centre hardly moves with a camera rotation, since the solve
        placed the camera to agree there; a rotation shows across the rest of the body). inf
        without a comparison."""
        if self.heldout_mm is None or self.heldout_deg is None:
            return float("inf")
        return self.heldout_mm + HELDOUT_LEVER_M * np.radians(self.heldout_deg) * M_TO_MM


@dataclass(frozen=True, slots=True)
class Disagreement:
    """One camera at one held-out position against the other cameras' mean cube, in the reference
    frame: ``centre_m`` (3,) its cube centre minus theirs; ``rotation`` (3,) the rotation vector
    (rad) taking their cube's orientation to its own; ``camera_m`` (3,) the camera centre's error
    this implies (the rotation about the cube's centre carried to the camera, plus the centre offset)."""

    serial: str
    centre_m: np.ndarray
    rotation: np.ndarray
    camera_m: np.ndarray


@dataclass(frozen=True, slots=True)
class ModelSpread:
    """How far apart two depth models the held-out check could not tell apart put one camera:
    rotation (deg) and centre (mm)."""

    rotation_deg: float
    translation_mm: float


def clearly_better(a: HeldOutError, b: HeldOutError) -> bool:
    """True when ``a``'s held-out error (``combined_mm``) is below ``b``'s by more than
    ``BOUND_SIGMAS`` standard errors of the difference (an RMS over n samples: RMS / sqrt(2 n))."""
    if a.count == 0 or b.count == 0:
        return False
    ea, eb = a.combined_mm, b.combined_mm
    if not (np.isfinite(ea) and np.isfinite(eb)):
        return False
    sigma = np.hypot(ea / np.sqrt(2 * a.count), eb / np.sqrt(2 * b.count))
    return bool(ea + BOUND_SIGMAS * sigma < eb)


def holdout_folds(centres: Mapping[str, np.ndarray], folds: int) -> list[tuple[str, ...]]:
    """Positions split into ``folds`` contiguous regions: sorted along the direction the cube centres
    ``centres`` (position -> (3,) metres, any common frame) spread most, cut into equal runs.

    In a booth that direction is height, so a fold is a band of heights the solve without it never
    saw: the check predicts new places instead of interpolating between neighbours.
    """
    names = sorted(centres)
    count = min(folds, len(names))
    if count < 2:
        return []
    points = np.array([centres[name] for name in names], dtype=float)
    spread = points - points.mean(axis=0)
    direction = np.linalg.svd(spread, full_matrices=False)[2][0]
    ordered = [names[i] for i in np.argsort(spread @ direction, kind="stable")]
    return [tuple(sorted(run)) for run in np.array_split(np.array(ordered, dtype=object), count)]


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


def prediction_errors(
    poses: Sequence[tuple[str, np.ndarray]],
    camera_centres: Mapping[str, np.ndarray],
    non_voters: frozenset[str] = frozenset(),
) -> list[Disagreement]:
    """Each camera's cube at one position against the others' mean (see :class:`Disagreement`).

    ``poses``: (serial, reference_from_cube (4, 4)); ``camera_centres``: serial -> (3,) metres;
    ``non_voters``: cameras left out of the others' mean, unless no other camera is left.
    """
    errors = []
    for i, (serial, pose) in enumerate(poses):
        others = np.array([p for j, (other, p) in enumerate(poses) if j != i and other not in non_voters])
        if len(others) == 0:
            others = np.array([p for j, (_, p) in enumerate(poses) if j != i])
        if len(others) == 0:
            continue
        predicted_centre = others[:, :3, 3].mean(axis=0)
        rotation = (Rotation.from_matrix(pose[:3, :3]) * Rotation.from_matrix(others[:, :3, :3]).mean().inv())
        rotvec = rotation.as_rotvec()
        centre = pose[:3, 3] - predicted_centre
        # The camera saw its cube turned by ``rotation`` about the cube: its own centre is off by that
        # turn applied to its lever from the cube, plus the cube's own offset.
        lever = camera_centres[serial] - pose[:3, 3]
        errors.append(Disagreement(serial, centre, rotvec, rotation.apply(lever) - lever + centre))
    return errors


def _bound(vectors: np.ndarray) -> float:
    """The systematic part of ``vectors`` (n, 3): the length of their mean, less what sampling noise
    alone adds to a mean's length, plus ``BOUND_SIGMAS`` standard errors (same unit as ``vectors``)."""
    mean = vectors.mean(axis=0)
    if len(vectors) < 2:
        return float(np.linalg.norm(mean))
    standard_error_sq = float(np.sum((vectors - mean) ** 2)) / (len(vectors) - 1) / len(vectors)
    systematic = np.sqrt(max(float(mean @ mean) - standard_error_sq, 0.0))
    return float(systematic + BOUND_SIGMAS * np.sqrt(standard_error_sq))


def _summarise(serial: str, samples: Sequence[Disagreement]) -> HeldOutError:
    centres = np.array([d.centre_m for d in samples])
    rotations = np.array([d.rotation for d in samples])
    cameras = np.array([d.camera_m for d in samples])
    return HeldOutError(
        serial=serial,
        heldout_mm=float(np.sqrt(np.mean(np.sum(centres**2, axis=1))) * M_TO_MM),
        heldout_deg=float(np.degrees(np.sqrt(np.mean(np.sum(rotations**2, axis=1))))),
        count=len(samples),
        predicted_mm=_bound(cameras) * M_TO_MM,
        predicted_deg=float(np.degrees(_bound(rotations))),
    )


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
    disagreement is its cube's against the mean of the other cameras' cubes there.
    ``symmetries``: ``(serial, position)`` -> symmetry index. Cameras never compared are absent.
    """
    compared: list[tuple[list[tuple[str, np.ndarray]], dict[str, np.ndarray]]] = []
    for fold in folds:
        held = set(fold)
        model = solve([o for o in observations if o.position not in held])
        test = [
            o
            for o in observations
            if o.position in held and o.serial in model.transforms and (o.serial, o.position) in symmetries
        ]
        corrected = correct_observations(test, model.corrections, intrinsics)
        centres = {serial: transform[:3, 3] for serial, transform in model.transforms.items()}
        compared.extend((poses, centres) for poses in _cube_poses(corrected, model, symmetries).values())
    first = _compare(compared, frozenset())
    # A camera found off does not vote on the others: one turned camera would otherwise drag the
    # consensus at every position it shares, and its neighbours with it.
    off = frozenset(serial for serial, error in first.items() if not within_target(error))
    return _compare(compared, off) if off else first


def _compare(
    compared: Sequence[tuple[Sequence[tuple[str, np.ndarray]], Mapping[str, np.ndarray]]], non_voters: frozenset[str]
) -> dict[str, HeldOutError]:
    samples: dict[str, list[Disagreement]] = {}
    for poses, centres in compared:
        for disagreement in prediction_errors(poses, centres, non_voters):
            samples.setdefault(disagreement.serial, []).append(disagreement)
    return {serial: _summarise(serial, values) for serial, values in samples.items()}


def within_target(heldout: HeldOutError, is_reference: bool = False) -> bool:
    """True when ``heldout``'s predicted accuracy is within ``TARGET_MM`` / ``TARGET_DEG``; the
    reference defines the frame and so cannot be off (its disagreements are the others')."""
    if heldout.heldout_mm is None or heldout.heldout_deg is None:
        return False
    return is_reference or ((heldout.predicted_mm or 0.0) <= TARGET_MM and (heldout.predicted_deg or 0.0) <= TARGET_DEG)


def verdict(
    is_reference: bool,
    positions: int,
    uncertainty: PoseUncertainty,
    heldout: HeldOutError | None,
    spread: ModelSpread | None = None,
) -> tuple[str, str]:
    """``("ok" | "weak" | "failed", reason)`` for one calibrated camera.

    "ok" only when the held-out positions predict the camera's pose within the product's target
    (``TARGET_MM``, ``TARGET_DEG``), the depth models the check cannot tell apart agree on it that
    well, it shared ``MIN_POSITIONS`` positions and the data constrain its pose that well; "failed"
    when its cube lands beyond ``FAILED_HELDOUT_MM`` / ``FAILED_HELDOUT_DEG`` from the others'
    (consistency); "weak" otherwise. The consistency is not held to the target itself: it includes
    each single view's own noise, which the prediction averages out. ``positions``: how many
    positions it shared with other cameras; ``uncertainty``: its formal 1-sigma (zero for the
    reference); ``heldout``: its held-out error, None if never checked; ``spread``: how far apart
    two depth models the held-out check could not tell apart put it (beyond the target: "weak").
    """
    if heldout is None or heldout.heldout_mm is None or heldout.heldout_deg is None or heldout.count < MIN_HELDOUT:
        return "weak", "too few held-out comparisons to check this camera (it shares few positions with others)"
    consistency = f"{heldout.heldout_mm:.2f} mm / {heldout.heldout_deg:.3f} deg"
    predicted = f"{heldout.predicted_mm or 0.0:.2f} mm / {heldout.predicted_deg or 0.0:.3f} deg"
    measured = (f"at {heldout.count} held-out positions its cube agrees with the others to {consistency}; "
                f"predicted pose accuracy {predicted}")
    target = f"{TARGET_MM:.1f} mm / {TARGET_DEG:.1f} deg"
    if heldout.heldout_mm > FAILED_HELDOUT_MM or heldout.heldout_deg > FAILED_HELDOUT_DEG:
        return (
            "failed",
            f"{measured}: its cube lands far from the other cameras' (limit {FAILED_HELDOUT_MM:.0f} mm / "
            f"{FAILED_HELDOUT_DEG:.1f} deg); check its mount and recordings",
        )
    if not within_target(heldout, is_reference):
        why = ("its cube also disagrees with the others' by more than the target, so its depth error is not what "
               "the model corrects" if heldout.heldout_mm > TARGET_MM or heldout.heldout_deg > TARGET_DEG
               else "the held-out positions do not show it that well")
        return "weak", f"{measured}: the prediction exceeds the target {target}; {why}; check it on a known object"
    if spread is not None and (spread.rotation_deg > TARGET_DEG or spread.translation_mm > TARGET_MM):
        return "weak", (f"{measured}, but with and without a depth field it fits the held-out positions "
                        f"equally well and the two put it {spread.rotation_deg:.3f} deg / "
                        f"{spread.translation_mm:.2f} mm apart; check it on a known object (booth fuse)")
    if positions < MIN_POSITIONS:
        return "weak", f"{measured}, but it shared only {positions} positions (want {MIN_POSITIONS})"
    if not is_reference and (uncertainty.rotation_deg > TARGET_DEG or uncertainty.translation_mm > TARGET_MM):
        return "weak", (
            f"{measured}, but the data hardly constrain its pose (1-sigma "
            f"{uncertainty.rotation_deg:.3f} deg / {uncertainty.translation_mm:.2f} mm)"
        )
    return "ok", measured

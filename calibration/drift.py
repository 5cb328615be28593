"""Drift of each camera on a parked cube, with its uncertainty, and the re-location of a moved one.

At each parked capture every camera's cube, mapped into the reference frame with the current
extrinsics, is compared with the cube the *other* cameras fix there. A camera that moved since the
calibration sees the cube moved by the inverse of its own motion, so its disagreement with the
others is its drift; one bumped camera stands out while the others agree.

Every cube pose is a measurement with a covariance (6 x 6: rotation about the cube's centre in
radians, then the centre in metres, reference frame):

- from the fit: the point-to-plane normal equations of the faces seen, with each point's noise
  the face's RMS residual and one independent sample per ``pixels_per_sample`` points (stereo
  matching correlates neighbouring pixels' depth). Three faces fix all six directions; two leave
  the centre along their shared edge to the outline (``CubeObservation.edge_centre_sigma_m``);
  one fixes only its plane (its tilt and the centre along its normal). Directions no face fixes
  get ``UNOBSERVED_SIGMA`` and drop out of the comparison;
- from the calibration itself: a calibration predicts a new capture only as well as it predicted
  the positions it held out (``CalibrationSigma``: the document's held-out error per camera, RMS
  of the cube-centre distance and rotation angle to the other cameras; the paper method's
  residuals where there is none), added isotropically to each camera's pose.

The others' cubes are fused by their information (a two-face view adds nothing along its edge),
after leaving out, one at a time, any that disagrees significantly with the rest (a second bumped
camera must not drag the cube);
the camera's disagreement ``d`` with the fused cube has covariance ``S = S_own + S_fused``. Its
significance is the Mahalanobis distance ``d^T S^-1 d`` over the observed directions (chi-square
with as many degrees of freedom), expressed as the equivalent normal deviate ("sigma"). A quiet
night's apparent drift is what ``S`` predicts; a camera counts as moved only when its drift is
both beyond the threshold and significant (``DriftParams.significance``). ``mm`` and ``deg`` are
the observed part of the disagreement (cube centre, rotation), ``sigma_mm`` / ``sigma_deg`` the
RMS of their norms that noise and the calibration's error alone would give.

Re-location (:func:`relocate`) applies the correction that takes the camera's cube onto the one
the stable cameras fix, in the directions its views observe, and keeps its pose in the others.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2, norm

from calibration.cube_symmetry import mean_pose, resolve_against, resolve_labelling, symmetry_transforms
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.transforms import make_transform

M_TO_MM = 1000.0
POSE_DOF = 6
UNOBSERVED_SIGMA = 1.0  # metres or radians: a direction no face fixes, far beyond any drift
OBSERVED_LIMIT = 0.05  # a direction with a sigma below this (m or rad) counts as observed
# Without a held-out error or residual in the document, the calibration's own error at a new
# capture is taken as about what the default method measures on the virtual booth's held-out positions.
DEFAULT_CALIBRATION_MM = 0.5
DEFAULT_CALIBRATION_DEG = 0.05


@dataclass(frozen=True, slots=True)
class DriftParams:
    """Settings of the drift measurement.

    ``min_others``: other cameras that must see a capture for a camera's drift to be measured
    there. ``pixels_per_sample``: points per independent noise sample (stereo depth is correlated
    over about a 3 x 3 pixel window). ``significance``: the Mahalanobis deviate (in normal
    sigmas, two-sided) beyond which a drift is not noise (4.0: one false alarm in 16,000 quiet
    camera-nights, once in about four years on a 12-camera booth, where the uncertainty is right).
    """

    min_others: int = 2
    pixels_per_sample: float = 9.0
    significance: float = 4.0

    def __post_init__(self) -> None:
        if self.min_others < 1:
            raise CalibrationError(f"DriftParams.min_others={self.min_others} must be >= 1")
        if not self.pixels_per_sample >= 1 or not self.significance > 0:
            raise CalibrationError("DriftParams needs pixels_per_sample >= 1 and significance > 0")


@dataclass(frozen=True, slots=True)
class CalibrationSigma:
    """How well a calibration predicts one camera's cube at a new capture: RMS of the cube-centre
    distance in mm and of the rotation angle in deg to the other cameras' cubes."""

    mm: float
    deg: float

    def covariance(self) -> np.ndarray:
        """(6, 6) isotropic covariance (rad^2, m^2) whose norms have these RMS values."""
        rotation, translation = np.radians(self.deg) ** 2 / 3, (self.mm / M_TO_MM) ** 2 / 3
        return np.diag([rotation] * 3 + [translation] * 3)


DEFAULT_CALIBRATION_SIGMA = CalibrationSigma(DEFAULT_CALIBRATION_MM, DEFAULT_CALIBRATION_DEG)


@dataclass(frozen=True, slots=True, eq=False)
class CameraDrift:
    """One camera's drift on the parked captures under one calibration.

    ``mm`` / ``deg``: the observed part of its cube's disagreement with the other cameras' (centre
    distance, rotation angle), mean over the captures; ``sigma_mm`` / ``sigma_deg``: the RMS of
    those that noise and the calibration's own error give; ``significance``: the disagreement's
    Mahalanobis deviate in sigmas (see the module docstring); ``faces``: the most faces it saw at
    a capture; ``observed``: how many of the six directions its views fix. All None (0) when it
    was not measured, and ``note`` says why. ``correction`` (4, 4): the rigid motion in the
    reference frame taking its cube onto the others' (``T_new = correction @ T_current``) in the
    observed directions, mean over the captures.
    """

    serial: str
    mm: float | None
    deg: float | None
    captures: int
    sigma_mm: float | None = None
    sigma_deg: float | None = None
    significance: float | None = None
    faces: int = 0
    observed: int = 0
    note: str = ""
    correction: np.ndarray | None = field(default=None, repr=False)

    @property
    def measured(self) -> bool:
        """True when at least one capture measured it."""
        return self.mm is not None

    def beyond(self, threshold_mm: float, threshold_deg: float) -> bool:
        """True when its drift exceeds either threshold."""
        return self.mm is not None and (self.mm > threshold_mm or (self.deg or 0.0) > threshold_deg)

    def moved(self, threshold_mm: float, threshold_deg: float, significance: float) -> bool:
        """Beyond a threshold and significant: noise and the calibration's error do not explain it."""
        return self.beyond(threshold_mm, threshold_deg) and (self.significance or 0.0) > significance


@dataclass(frozen=True, slots=True, eq=False)
class _Cube:
    """One camera's cube at one capture: pose (4, 4) in the reference frame and covariance (6, 6)
    of its fit alone (``fit``) and with the calibration's error (``total``)."""

    observation: CubeObservation
    pose: np.ndarray
    fit: np.ndarray
    total: np.ndarray


def _skew_rows(normal: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return np.cross(normal, offsets)


def fit_covariance(observation: CubeObservation, params: DriftParams = DriftParams()) -> np.ndarray:
    """Covariance (6, 6) of an observation's cube pose in its camera frame: rotation about the
    cube's centre (rad), then the centre (m), from its faces' points and, with two faces, the
    outline along their edge; ``UNOBSERVED_SIGMA`` where nothing fixes it."""
    centre = observation.camera_from_cube[:3, 3]
    information = np.zeros((POSE_DOF, POSE_DOF))
    for k, face in enumerate(observation.faces):
        normal = observation.camera_from_cube[:3, k]
        rows = np.hstack([_skew_rows(normal, face.points - centre), np.broadcast_to(-normal, face.points.shape)])
        sigma = max(face.rms_m, np.finfo(float).eps)
        information += rows.T @ rows / (sigma**2 * params.pixels_per_sample)
    if observation.pose_known and not observation.complete:
        edge = np.concatenate([np.zeros(3), -observation.camera_from_cube[:3, 2]])
        information += np.outer(edge, edge) / observation.edge_centre_sigma_m**2
    information += np.eye(POSE_DOF) / UNOBSERVED_SIGMA**2
    return np.linalg.inv(information)


def _rotated(covariance: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """A (6, 6) pose covariance in another frame, rotated by ``rotation`` (3, 3)."""
    block = np.kron(np.eye(2), rotation)
    return block @ covariance @ block.T


def _observed(covariance: np.ndarray) -> np.ndarray:
    """Orthonormal directions (6, r) a (6, 6) covariance observes (sigma below ``OBSERVED_LIMIT``),
    each within the rotation or the translation block."""
    directions = []
    for block in (slice(0, 3), slice(3, 6)):
        variances, vectors = np.linalg.eigh(covariance[block, block])
        for variance, vector in zip(variances, vectors.T, strict=True):
            if variance < OBSERVED_LIMIT**2:
                padded = np.zeros(POSE_DOF)
                padded[block] = vector
                directions.append(padded)
    return np.array(directions).T.reshape(POSE_DOF, -1)


def _cubes(
    observations: Sequence[CubeObservation],
    transforms: Mapping[str, np.ndarray],
    calibration: Mapping[str, CalibrationSigma],
    params: DriftParams,
) -> dict[str, dict[str, _Cube]]:
    """position -> serial -> the camera's cube there, for cameras with a transform."""
    by_position: dict[str, dict[str, _Cube]] = {}
    for observation in observations:
        transform = transforms.get(observation.serial)
        if transform is None:
            continue
        fit = _rotated(fit_covariance(observation, params), transform[:3, :3])
        sigma = calibration.get(observation.serial, DEFAULT_CALIBRATION_SIGMA)
        cube = _Cube(observation, transform @ observation.camera_from_cube, fit, fit + sigma.covariance())
        by_position.setdefault(observation.position, {})[observation.serial] = cube
    return by_position


def _fuse(cubes: Sequence[_Cube]) -> tuple[np.ndarray, np.ndarray]:
    """The information-weighted mean pose (4, 4) of cubes and its covariance (6, 6), in the
    labelling of the one with the most faces."""
    anchor = max(range(len(cubes)), key=lambda i: (len(cubes[i].observation.faces), -i))
    poses = np.array([cube.pose for cube in cubes])
    labelled = poses @ symmetry_transforms()[resolve_labelling(poses, anchor)]
    start = labelled[anchor]
    information = np.zeros((POSE_DOF, POSE_DOF))
    weighted = np.zeros(POSE_DOF)
    for cube, pose in zip(cubes, labelled, strict=True):
        weight = np.linalg.inv(cube.total)
        information += weight
        weighted += weight @ _difference(pose, start)
    covariance = np.linalg.inv(information)
    return _apply(covariance @ weighted, start), covariance


def _difference(pose: np.ndarray, base: np.ndarray) -> np.ndarray:
    """(6,) rotation vector of ``pose`` against ``base`` (reference frame, about the cube's centre)
    and the centre's offset, both poses in one labelling."""
    rotation = Rotation.from_matrix(pose[:3, :3] @ base[:3, :3].T).as_rotvec()
    return np.concatenate([rotation, pose[:3, 3] - base[:3, 3]])


def _apply(delta: np.ndarray, base: np.ndarray) -> np.ndarray:
    """The pose ``base`` turned by ``delta[:3]`` about its centre and moved by ``delta[3:]``."""
    return make_transform(Rotation.from_rotvec(delta[:3]).as_matrix() @ base[:3, :3], base[:3, 3] + delta[3:])


@dataclass(frozen=True, slots=True, eq=False)
class _Capture:
    """One camera's disagreement at one capture: ``delta`` (6,) against the fused others, its
    covariance (6, 6), the observed directions (6, r), and the cube centre (3,)."""

    delta: np.ndarray
    covariance: np.ndarray
    observed: np.ndarray
    centre: np.ndarray
    faces: int


def _capture(own: _Cube, others: Sequence[_Cube]) -> _Capture:
    fused, fused_covariance = _fuse(others)
    pose = own.pose @ symmetry_transforms()[resolve_against(fused, own.pose[None])[0]]
    covariance = own.total + fused_covariance
    observed = _observed(own.fit)
    delta = observed @ observed.T @ _difference(pose, fused)  # only what its faces fix
    return _Capture(delta, covariance, observed, fused[:3, 3], len(own.observation.faces))


def _significance(delta: np.ndarray, covariance: np.ndarray, observed: np.ndarray) -> float:
    """The Mahalanobis deviate of ``delta`` over the ``observed`` directions, as a normal sigma."""
    if observed.shape[1] == 0:
        return 0.0
    projected = observed.T @ covariance @ observed
    distance = float(observed.T @ delta @ np.linalg.solve(projected, observed.T @ delta))
    return float(norm.isf(chi2.sf(distance, observed.shape[1]) / 2))


def _rms_norms(covariance: np.ndarray, observed: np.ndarray) -> tuple[float, float]:
    """RMS of the rotation norm (deg) and centre distance (mm) that ``covariance`` gives in the
    ``observed`` directions."""
    projector = observed @ observed.T
    projected = projector @ covariance @ projector
    return float(np.degrees(np.sqrt(np.trace(projected[:3, :3])))), float(
        np.sqrt(np.trace(projected[3:, 3:])) * M_TO_MM
    )


def _consistent(cubes: Mapping[str, _Cube], params: DriftParams) -> list[str]:
    """The cameras at one capture whose cubes agree: the one most significantly off the others is
    left out, in turn, while one is beyond ``params.significance`` (so a bumped camera does not
    drag the cube the others fix)."""
    members = list(cubes)
    while len(members) > params.min_others + 1:
        scores = {}
        for serial in members:
            capture = _capture(cubes[serial], [cubes[other] for other in members if other != serial])
            scores[serial] = _significance(capture.delta, capture.covariance, capture.observed)
        worst = max(scores, key=lambda serial: scores[serial])
        if scores[worst] <= params.significance:
            break
        members.remove(worst)
    return members


def _combine(serial: str, captures: Sequence[_Capture]) -> CameraDrift:
    """Mean over captures; the covariance is not divided by their number: the calibration's own
    error, which dominates, is the same at every capture of a parked cube."""
    delta = np.mean([c.delta for c in captures], axis=0)
    covariance = np.mean([c.covariance for c in captures], axis=0)
    observed = max(captures, key=lambda c: c.observed.shape[1]).observed
    sigma_deg, sigma_mm = _rms_norms(covariance, observed)
    corrections = np.array([_correction(c) for c in captures])
    return CameraDrift(
        serial=serial,
        mm=float(np.linalg.norm(delta[3:]) * M_TO_MM),
        deg=float(np.degrees(np.linalg.norm(delta[:3]))),
        captures=len(captures),
        sigma_mm=sigma_mm,
        sigma_deg=sigma_deg,
        significance=_significance(delta, covariance, observed),
        faces=max(c.faces for c in captures),
        observed=observed.shape[1],
        correction=mean_pose(corrections),
    )


def _correction(capture: _Capture) -> np.ndarray:
    """The reference-frame motion (4, 4) taking the camera's cube onto the others': the inverse
    of its disagreement, about the cube's centre."""
    turn = Rotation.from_rotvec(-capture.delta[:3]).as_matrix()
    return make_transform(turn, capture.centre - turn @ (capture.centre + capture.delta[3:]))


def measure_drift(
    observations: Sequence[CubeObservation],
    transforms: Mapping[str, np.ndarray],
    serials: Sequence[str],
    calibration: Mapping[str, CalibrationSigma] | None = None,
    params: DriftParams = DriftParams(),  # frozen, so one shared default is safe
    anchors: Sequence[str] | None = None,
) -> dict[str, CameraDrift]:
    """Every camera's drift on the parked captures under ``transforms`` (serial -> 4x4
    ``T_reference_from_camera``), in the order of ``serials``.

    ``observations``: the parked captures (any number of faces; depth-corrected as the
    calibration measured its own). ``calibration``: the calibration's own error per camera
    (``CalibrationSigma``; default ``DEFAULT_CALIBRATION_SIGMA``). ``anchors``: the cameras whose
    cubes fix the reference cube (default: all but the one measured).
    """
    calibration = calibration or {}
    captures: dict[str, list[_Capture]] = {serial: [] for serial in serials}
    for by_serial in _cubes(observations, transforms, calibration, params).values():
        consistent = _consistent({s: c for s, c in by_serial.items() if anchors is None or s in anchors}, params)
        for serial, own in by_serial.items():
            others = [by_serial[other] for other in consistent if other != serial]
            if len(others) >= params.min_others and serial in captures:
                captures[serial].append(_capture(own, others))
    drift = {}
    for serial in serials:
        if captures[serial]:
            drift[serial] = _combine(serial, captures[serial])
        else:
            seen = any(o.serial == serial for o in observations)
            note = (
                "not calibrated" if serial not in transforms
                else f"fewer than {params.min_others} other cameras saw the parked cube with it" if seen
                else "did not see the parked cube"
            )
            drift[serial] = CameraDrift(serial, None, None, 0, note=note)
    return drift


def moved_cameras(
    drift: Mapping[str, CameraDrift], threshold_mm: float, threshold_deg: float, params: DriftParams = DriftParams()
) -> list[str]:
    """Cameras whose drift is beyond either threshold and significant, in the given order."""
    return [s for s, d in drift.items() if d.moved(threshold_mm, threshold_deg, params.significance)]


def relocate(
    serial: str,
    observations: Sequence[CubeObservation],
    transforms: Mapping[str, np.ndarray],
    stable: Sequence[str],
    calibration: Mapping[str, CalibrationSigma] | None = None,
    params: DriftParams = DriftParams(),
) -> np.ndarray | None:
    """The new ``T_reference_from_camera`` (4, 4) of a moved camera, or None when fewer than
    ``params.min_others`` stable cameras saw a parked capture with it: its current pose moved by
    the correction that takes its cube onto the stable cameras' (in the directions its views fix;
    the rest of its pose stays)."""
    drift = measure_drift(
        [o for o in observations if o.serial == serial or o.serial in stable],
        transforms, [serial], calibration, params, anchors=stable,
    )[serial]
    if drift.correction is None:
        return None
    return drift.correction @ transforms[serial]

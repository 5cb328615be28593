"""Settings of the global refinement and the robust losses it may use."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibration.depth_model import DEFAULT_FIELD_ORDER, field_terms
from calibration.errors import CalibrationError


def _huber(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scipy's huber loss: quadratic in the residual up to the scale, linear beyond."""
    small = z <= 1
    root = np.sqrt(np.maximum(z, 1.0))  # the quadratic branch never divides
    return np.where(small, z, 2 * root - 1), np.where(small, 1.0, 1 / root), np.where(small, 0.0, -0.5 / root**3)


# rho(z) and its first two derivatives of the squared scaled residual z: scipy's least_squares losses.
LOSSES: dict[str, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
    "linear": lambda z: (z, np.ones_like(z), np.zeros_like(z)),
    "soft_l1": lambda z: (2 * (np.sqrt(1 + z) - 1), (1 + z) ** -0.5, -0.5 * (1 + z) ** -1.5),
    "huber": _huber,
    "cauchy": lambda z: (np.log1p(z), 1 / (1 + z), -1 / (1 + z) ** 2),
    "arctan": lambda z: (np.arctan(z), 1 / (1 + z**2), -2 * z / (1 + z**2) ** 2),
}


@dataclass(frozen=True, slots=True)
class RefinementParams:
    """Settings of the global refinement; metres unless named otherwise.

    ``depth_self_calibration``: estimate a smooth depth field per camera besides its scale (off:
    rigid poses and one scale per camera). ``field_order``: highest cosine order of the field;
    ``field_prior_rms``: the Tikhonov prior's standard deviation of each field coefficient
    (relative depth); ``min_field_observations``: a camera's field is only free with this many
    observations. ``max_points_per_face`` face points per face enter the solve (seeded subsample),
    ``holdout_points_per_face`` in the held-out check's solves.
    ``robust_loss`` / ``robust_scale_m``: scipy's loss and its scale (quadratic below it);
    ``point_sigma_m`` is the noise of one point residual, which weighs the prior against the data.
    An observation whose RMS residual exceeds ``outlier_factor`` times the median and
    ``outlier_floor_m`` is dropped before the second solve. ``holdout_folds``: folds over positions
    of the held-out check (0: no check, every eligible field is kept); a camera keeps its field
    only where its held-out error with the field is below its error without, plus
    ``field_tolerance_mm``. ``max_evaluations`` caps each solve. ``scene_planes``: add the floor
    and walls the observations carry as shared planes for the cameras with a depth field (see the
    package docstring; the rigid model, ``depth_self_calibration=False``, uses none), with up to
    ``max_points_per_plane`` points per camera and plane (seeded subsample over its observations;
    the held-out check's solves take the same share of them as of the face points).
    """

    depth_self_calibration: bool = True
    field_order: int = DEFAULT_FIELD_ORDER
    field_prior_rms: float = 0.002  # twice the ~0.1 % RMS of D4xx non-flatness: the prior barely pulls
    min_field_observations: int = 4  # two per cube band is the least that pins a tilt in each band
    max_points_per_face: int = 300
    holdout_points_per_face: int = 100  # the held-out check compares models: fewer points suffice
    robust_loss: str = "soft_l1"
    robust_scale_m: float = 0.003  # ~1.5 x the D4xx depth noise at the cube's distance
    point_sigma_m: float = 0.002  # ~ D4xx depth noise at 1-1.5 m
    # Good observations' RMS residuals spread to about twice their median (0.6-1 mm on the virtual
    # booth's sets, worst 1.2-2.1 mm).
    outlier_factor: float = 3.0
    outlier_floor_m: float = 0.0025
    max_evaluations: int = 30  # warm-started solves converge in 3-10
    holdout_folds: int = 4
    field_tolerance_mm: float = 0.0
    scene_planes: bool = True
    # Per camera and plane, pooled over its observations. On the virtual booth's sets (7 measured)
    # 1600 lowered the worst camera's error against the truth in every one; 400 helped in about
    # half, 3200 less than 1600: the planes' own small errors (flying pixels, corners) begin to count.
    max_points_per_plane: int = 1600
    seed: int = 0

    def __post_init__(self) -> None:
        if self.robust_loss not in LOSSES:
            raise CalibrationError(f"RefinementParams.robust_loss={self.robust_loss!r} is not one of {tuple(LOSSES)}")
        for name in ("field_prior_rms", "robust_scale_m", "point_sigma_m", "outlier_factor", "outlier_floor_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"RefinementParams.{name} must be finite and > 0, got {value}")
        if (
            min(self.max_points_per_face, self.holdout_points_per_face, self.max_points_per_plane) < 3
            or self.max_evaluations < 1
            or (self.holdout_folds < 0)
        ):
            raise CalibrationError(
                "RefinementParams needs max_points_per_face >= 3, max_points_per_plane >= 3, max_evaluations >= 1 "
                "and holdout_folds >= 0"
            )
        if self.holdout_folds == 1:
            raise CalibrationError("RefinementParams.holdout_folds must be 0 (off) or >= 2")
        field_terms(self.field_order)  # validates the order


DEFAULT_PARAMS = RefinementParams()  # frozen, so one shared default is safe

"""The global method: one sparse least squares over every camera pose, cube pose and depth model.

Starting from the graph solution (its resolved symmetries and cube poses put every observation in
one labelling per position), every camera's ``T_reference_from_camera`` (the reference camera's
fixed at identity), every position's ``T_reference_from_cube`` and every camera's depth correction
(a scale, and a smooth field where the data constrain it, see ``calibration.depth_model``) are
solved together. Each residual is one (subsampled) face point's distance to its face plane of the
known cube model; point ``p`` of camera ``c`` at position ``k``::

    q = p * s_c * (1 + field_c(u, v))                       corrected point, camera frame
    r = n_k . (R_c q + t_c - t_k) - edge / 2                n_k = R_k n: face normal, reference frame
    rho = r / (s_c * (1 + field_c(u, v)))                   in the sensor's own units

Dividing by the correction is the maximum-likelihood weighting for noise that lives in the sensor's
units; measured in the corrected frame, shrinking every camera's points would shrink the noise too
and the solver would lower every scale (DESIGN.md section 6). The known edge fixes every scale,
the reference camera's included, and the cube's right angles seen from several positions and by
several cameras fix the field's tilt, which would otherwise pass for a camera rotation. The field's
coefficients have a Tikhonov prior so that where the cube never was the field stays near zero.

The booth's floor and walls are planar and fill most of every image (``calibration.scene_planes``).
Every camera's planes are brought into the reference frame with the starting poses and grouped into
physical planes; each plane seen by two or more cameras with a depth field becomes an unknown (unit normal ``n_j``, two
tangent parameters, and offset ``d_j``), and a subsample of each camera's inlier points of it adds::

    rho = w_cj * (n_j . (R_c q + t_c) - d_j) / (s_c * (1 + field_c(u, v)))

with ``q`` the corrected point as above and ``w_cj = point_sigma / sigma(z)`` at the point's depth
``z``: stereo depth noise grows as ``z^2``, scaled to the scatter of that camera's points of the
plane (the far walls' points are noisier than the cube's). These tie the cameras' depth fields
and scales together across the whole image, where the cube never was.
Nothing is chained row to row. Observations still far off after the solve are dropped and the
problem is solved once more.

The default method (:func:`refine_global`) solves with rigid poses and scales first, then with the
depth fields, checks both on held-out positions (``calibration.uncertainty``) and keeps each
camera's field only where its held-out error improves.

The package follows the method's seams: ``params`` (settings, losses), ``problem`` (problem
assembly: unknowns, layout, face and plane rows), ``residuals`` (residuals, analytic Jacobian,
sparsity, preconditioner), ``solver`` (the trust-region solve), ``selection`` (outlier rejection,
held-out checks, the choice of depth fields) and ``method`` (end to end, the ``CalibrationResult``).
"""

from __future__ import annotations

from calibration.refinement.method import METHOD, OUTLIER_PREFIX, assemble_result, refine_global
from calibration.refinement.params import LOSSES, RefinementParams
from calibration.refinement.problem import (
    CameraState,
    Layout,
    Problem,
    Runs,
    State,
    build_problem,
    find_runs,
    initial_vector,
    make_layout,
    unpack,
)
from calibration.refinement.residuals import (
    Preconditioner,
    Sparsity,
    identity_preconditioner,
    jacobian_matrix,
    left_jacobians,
    make_preconditioner,
    make_sparsity,
    residual_vector,
    sparsity_pattern,
)
from calibration.refinement.selection import GlobalFit, GlobalRefinement, can_refine, fit_global, refine_global_details
from calibration.refinement.solver import Solution, solve, trust_region_solve

__all__ = [
    "LOSSES",
    "METHOD",
    "OUTLIER_PREFIX",
    "CameraState",
    "GlobalFit",
    "GlobalRefinement",
    "Layout",
    "Preconditioner",
    "Problem",
    "RefinementParams",
    "Runs",
    "Solution",
    "Sparsity",
    "State",
    "assemble_result",
    "build_problem",
    "can_refine",
    "find_runs",
    "fit_global",
    "identity_preconditioner",
    "initial_vector",
    "jacobian_matrix",
    "left_jacobians",
    "make_layout",
    "make_preconditioner",
    "make_sparsity",
    "refine_global",
    "refine_global_details",
    "residual_vector",
    "solve",
    "sparsity_pattern",
    "trust_region_solve",
    "unpack",
]

"""The solver: robust trust-region least squares on the normal equations, and what a solve returns."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import OptimizeResult, least_squares

from calibration.depth_model import DepthCorrection
from calibration.errors import CalibrationError
from calibration.metrics import M_TO_MM
from calibration.refinement.params import LOSSES, RefinementParams
from calibration.refinement.problem import (
    POSE_PARAMS,
    CameraState,
    Layout,
    Problem,
    State,
    initial_vector,
    make_layout,
    unpack,
)
from calibration.refinement.residuals import (
    Evaluation,
    Preconditioner,
    evaluate,
    evaluation_residuals,
    jacobian_blocks,
    make_preconditioner,
    make_sparsity,
    row_groups,
    sparsity_pattern,
)
from calibration.result import SharedPlane
from calibration.transforms import make_transform
from calibration.uncertainty import PoseUncertainty, pose_uncertainty

SOLVER_TOLERANCE = 1e-9  # ftol / xtol / gtol: relative changes far below the noise (1e-10 only adds rejected steps)
# scipy's iterative inner solver (LSMR, the finite-difference check's) must solve each Gauss-Newton
# step accurately: with its default tolerance the steps are poor and the outer iterations run into the hundreds.
LSMR_TOLERANCE = 1e-10
TRUST_REGION_ITERATIONS = 10  # root-finding steps for the Levenberg-Marquardt parameter of a bounded step
TRUST_REGION_RTOL = 0.01  # a bounded step's length may miss the trust region's radius by this fraction
EPS = np.finfo(np.float64).eps


@dataclass(frozen=True, slots=True, eq=False)
class Solution:
    """A solved problem: the solver's ``optimum`` (in the preconditioned variables ``z``), ``normal``
    (size, size) ``J^T J`` of its loss-weighted Jacobian in ``z`` there, the ``state`` at
    ``x = x0 + B z`` and the same as :class:`CameraState` per serial and cube pose per position."""

    problem: Problem
    layout: Layout
    preconditioner: Preconditioner
    x: np.ndarray
    state: State
    optimum: OptimizeResult
    normal: np.ndarray
    cameras: dict[str, CameraState]
    cube_poses: dict[str, np.ndarray]

    def observation_rms_m(self) -> np.ndarray:
        """RMS point residual (O,) of every used observation, sensor units (metres)."""
        residuals = self.optimum.fun[: len(self.problem.points)]
        count = len(self.problem.observations)
        sums = np.bincount(self.problem.owner, residuals**2, minlength=count)
        return np.sqrt(sums / np.maximum(np.bincount(self.problem.owner, minlength=count), 1))

    def uncertainty(self) -> dict[str, PoseUncertainty]:
        """1-sigma pose uncertainty per camera from the Jacobian at the solution (see ``uncertainty``)."""
        columns = {
            serial: self.layout.camera_columns[i, :POSE_PARAMS]
            for i, serial in enumerate(self.problem.serials)
            if i > 0
        }
        optimum = self.optimum
        return pose_uncertainty(self.normal, len(optimum.fun), self.preconditioner.matrix, optimum.cost, columns)

    def shared_planes(self) -> tuple[SharedPlane, ...]:
        """The shared planes as solved, with their points' RMS residual (sensor units)."""
        problem = self.problem
        start = len(problem.points)
        residuals = self.optimum.fun[start : start + len(problem.plane_points)] / problem.plane_weights
        planes = []
        for j, serials in enumerate(problem.plane_serials):
            mine = residuals[problem.plane_index == j]
            rms_mm = float(np.sqrt(np.mean(mine**2)) * M_TO_MM)
            normal = self.state.plane_normals[j]
            planes.append(SharedPlane(normal, float(self.state.plane_offsets[j]), serials, len(mine), rms_mm))
        return tuple(planes)


def _robust_cost(residuals: np.ndarray, params: RefinementParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Half the robust sum of squares (metres^2) of residuals (R,) metres, the loss's slope (R,) and
    the Gauss-Newton weights (R,) of the rows, as scipy's least_squares takes them: its model of
    the cost is ``sum(weights * (J p)^2) / 2 + (slope * r) . J p``."""
    scale = params.robust_scale_m
    values, slope, curvature = LOSSES[params.robust_loss]((residuals / scale) ** 2)
    weights = np.maximum(slope + 2 * curvature * (residuals / scale) ** 2, EPS)
    return 0.5 * scale**2 * float(np.sum(values)), slope, weights


def _normal_equations(
    groups: Sequence[tuple[slice, np.ndarray]],
    blocks: Iterable[np.ndarray],
    weights: np.ndarray,
    residuals: np.ndarray,
    size: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``J^T diag(weights) J`` (size, size) and ``J^T residuals`` (size,) of the Jacobian given by its
    row groups (see :func:`row_groups`, :func:`jacobian_blocks`): one dense product per group."""
    normal, gradient = np.zeros((size, size)), np.zeros(size)
    for (rows, columns), block in zip(groups, blocks, strict=True):
        normal[np.ix_(columns, columns)] += block.T @ (block * weights[rows, None])
        gradient[columns] += block.T @ residuals[rows]
    return normal, gradient


def _trust_region_step(
    eigenvalues: np.ndarray, vectors: np.ndarray, gradient: np.ndarray, radius: float, alpha: float, rows: int
) -> tuple[np.ndarray, float]:
    """The step ``p`` of least ``|J p + r|`` within ``|p| <= radius`` and its Levenberg-Marquardt
    parameter ``alpha``, from ``J^T J = V diag(eigenvalues) V^T`` (eigenvalues ascending) and the
    gradient ``J^T r``: the Gauss-Newton step if it fits, else ``(J^T J + alpha I) p = -J^T r``
    with ``|p| = radius`` to 1 % (More 1977, as scipy's least_squares solves it; ``alpha`` the
    previous step's value warm-starts it)."""
    projected = vectors.T @ gradient
    singular = np.sqrt(np.maximum(eigenvalues, 0.0))
    full_rank = rows >= len(gradient) and singular[0] > EPS * rows * singular[-1]

    def excess(a: float) -> tuple[float, float]:
        """``|p(a)| - radius`` and its derivative in ``a``."""
        denominator = eigenvalues + a
        length = float(np.linalg.norm(projected / denominator))
        return length - radius, -float(np.sum(projected**2 / denominator**3)) / length

    if full_rank:
        step = -vectors @ (projected / eigenvalues)
        if np.linalg.norm(step) <= radius:
            return step, 0.0
    upper = float(np.linalg.norm(projected)) / radius
    lower = 0.0
    if full_rank:
        value, slope = excess(0.0)
        lower = -value / slope
    elif alpha == 0:
        alpha = max(1e-3 * upper, (lower * upper) ** 0.5)
    for _ in range(TRUST_REGION_ITERATIONS):
        if not lower <= alpha <= upper:
            alpha = max(1e-3 * upper, (lower * upper) ** 0.5)
        value, slope = excess(alpha)
        if value < 0:
            upper = alpha
        ratio = value / slope
        lower = max(lower, alpha - ratio)
        alpha -= (value + radius) * ratio / radius
        if abs(value) < TRUST_REGION_RTOL * radius:
            break
    step = -vectors @ (projected / (eigenvalues + alpha))
    return step * (radius / np.linalg.norm(step)), alpha


def _radius_update(radius: float, actual: float, predicted: float, step_norm: float) -> tuple[float, float]:
    """The next trust-region radius and the ratio of the actual to the predicted cost reduction."""
    ratio = actual / predicted if predicted > 0 else float(predicted == actual == 0)
    if ratio < 0.25:
        return 0.25 * step_norm, ratio
    if ratio > 0.75 and step_norm > 0.95 * radius:
        return 2.0 * radius, ratio
    return radius, ratio


def trust_region_solve(
    residuals: Callable[[np.ndarray], np.ndarray],
    normal_equations: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    size: int,
    params: RefinementParams,
) -> tuple[OptimizeResult, np.ndarray]:
    """Robust least squares from ``z = 0`` over ``size`` unknowns: scipy's trust-region reflective
    method without bounds (``least_squares(method="trf", x_scale="jac")`` with ``params``' loss,
    tolerance ``SOLVER_TOLERANCE`` and at most ``params.max_evaluations`` residual evaluations),
    each step solved exactly from the dense normal equations.

    ``normal_equations(z, weights, r)``: ``J^T diag(weights) J`` and ``J^T r`` of the Jacobian at
    ``z``, where ``residuals`` was evaluated last. There are only a few hundred unknowns however
    many rows, so the normal equations and their eigendecomposition cost about one Jacobian, where
    scipy's iterative inner solver took ~60 products with the whole Jacobian per step. Returns the
    optimum as scipy's (``x``, ``cost``, ``fun`` (residuals, without the loss), ``grad``,
    ``optimality``, ``nfev``, ``njev``, ``status``, ``success``) and ``J^T J`` (size, size) of the
    loss-weighted Jacobian there.
    """
    z = np.zeros(size)
    f = residuals(z)
    evaluations, linearisations = 1, 1
    cost, slope, weights = _robust_cost(f, params)
    normal, gradient = normal_equations(z, weights, slope * f)
    # x_scale="jac": the unknowns scaled by the loss-weighted Jacobian's column norms, never shrinking.
    column_norms = np.sqrt(np.diag(normal))
    column_norms[column_norms == 0] = 1.0
    radius, alpha, status = 1.0, 0.0, 0
    while True:
        if np.linalg.norm(gradient, ord=np.inf) < SOLVER_TOLERANCE:
            status = 1
        if status or evaluations == params.max_evaluations:
            break
        scale = 1.0 / column_norms
        hessian, scaled_gradient = normal * np.outer(scale, scale), scale * gradient
        eigenvalues, vectors = np.linalg.eigh(hessian)
        reduction = -1.0
        while reduction <= 0 and evaluations < params.max_evaluations:
            scaled_step, alpha = _trust_region_step(eigenvalues, vectors, scaled_gradient, radius, alpha, len(f))
            predicted = -(0.5 * scaled_step @ hessian @ scaled_step + scaled_gradient @ scaled_step)
            step = scale * scaled_step
            candidate = z + step
            f_new = residuals(candidate)
            evaluations += 1
            scaled_norm = float(np.linalg.norm(scaled_step))
            if not np.all(np.isfinite(f_new)):
                radius = 0.25 * scaled_norm
                continue
            reduction = cost - _robust_cost(f_new, params)[0]
            new_radius, ratio = _radius_update(radius, reduction, predicted, scaled_norm)
            small_cost = reduction < SOLVER_TOLERANCE * cost and ratio > 0.25
            small_step = np.linalg.norm(step) < SOLVER_TOLERANCE * (SOLVER_TOLERANCE + np.linalg.norm(z))
            status = 4 if small_cost and small_step else 2 if small_cost else 3 if small_step else 0
            if status:
                break
            alpha *= radius / new_radius
            radius = new_radius
        if reduction > 0:
            z, f = candidate, f_new
            linearisations += 1
            cost, slope, weights = _robust_cost(f, params)
            normal, gradient = normal_equations(z, weights, slope * f)
            column_norms = np.maximum(np.sqrt(np.diag(normal)), column_norms)
    optimum = OptimizeResult(
        x=z,
        cost=cost,
        fun=f,
        grad=gradient,
        optimality=float(np.linalg.norm(gradient, ord=np.inf)),
        nfev=evaluations,
        njev=linearisations,
        status=status,
        success=status > 0,
    )
    return optimum, normal


def solve(problem: Problem, params: RefinementParams, jacobian: str = "analytic") -> Solution:
    """Solve one problem: robust least squares in the whitened variables of :func:`make_preconditioner`.

    ``jacobian``: ``"analytic"`` (default: :func:`trust_region_solve` on the normal equations of the
    analytic Jacobian) or ``"2-point"``: scipy's least_squares itself, the same method with finite
    differences on the Jacobian's sparsity pattern and its iterative inner solver; slower, an
    independent check of both the analytic Jacobian and the solver.
    """
    layout = make_layout(problem)
    x0 = initial_vector(problem, layout)
    preconditioner = make_preconditioner(problem, layout, x0)
    matrix = preconditioner.matrix

    # The solver asks for the normal equations where it has just evaluated the residuals.
    @lru_cache(maxsize=1)
    def evaluated(z: bytes) -> Evaluation:
        return evaluate(problem, layout, x0 + matrix @ np.frombuffer(z))

    def residuals(z: np.ndarray) -> np.ndarray:
        return evaluation_residuals(problem, evaluated(z.tobytes()))

    if jacobian == "analytic":
        groups = row_groups(problem, layout)

        def normal_equations(z: np.ndarray, weights: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            blocks = jacobian_blocks(problem, layout, evaluated(z.tobytes()), preconditioner)
            return _normal_equations(groups, blocks, weights, r, layout.size)

        optimum, normal = trust_region_solve(residuals, normal_equations, layout.size, params)
    elif jacobian == "2-point":
        optimum = least_squares(
            residuals,
            np.zeros(layout.size),
            jac="2-point",
            jac_sparsity=sparsity_pattern(layout, make_sparsity(problem, layout)),
            method="trf",
            x_scale="jac",
            loss=params.robust_loss,
            f_scale=params.robust_scale_m,
            max_nfev=params.max_evaluations,
            ftol=SOLVER_TOLERANCE,
            xtol=SOLVER_TOLERANCE,
            gtol=SOLVER_TOLERANCE,
            tr_solver="lsmr",
            tr_options={"atol": LSMR_TOLERANCE, "btol": LSMR_TOLERANCE},
        )
        normal = (optimum.jac.T @ optimum.jac).toarray()
    else:
        raise CalibrationError(f"solve: jacobian must be 'analytic' or '2-point', got {jacobian!r}")
    x = x0 + matrix @ optimum.x
    state = unpack(problem, layout, x)
    cameras, cubes = _camera_states(problem, state), _cube_states(problem, state)
    return Solution(problem, layout, preconditioner, x, state, optimum, normal, cameras, cubes)


def _camera_states(problem: Problem, state: State) -> dict[str, CameraState]:
    cameras = {}
    for i, serial in enumerate(problem.serials):
        width, height = problem.image_sizes[i]
        coeffs = tuple(float(c) for c in state.fields[i]) if problem.field_free[i] else ()
        correction = DepthCorrection(float(state.scales[i]), coeffs, problem.field_order, width, height)
        cameras[serial] = CameraState(
            make_transform(state.camera_rotations[i], state.camera_translations[i]), correction
        )
    return cameras


def _cube_states(problem: Problem, state: State) -> dict[str, np.ndarray]:
    return {
        position: make_transform(state.cube_rotations[k], state.cube_translations[k])
        for k, position in enumerate(problem.positions)
    }

"""The model: residuals of face and plane points, their analytic Jacobian, sparsity and preconditioner."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, identity

from calibration.refinement.problem import (
    CAMERA_FIXED,
    PLANE_PARAMS,
    PLANE_TANGENTS,
    POSE_PARAMS,
    Layout,
    Problem,
    Runs,
    State,
    unpack,
)

SMALL_ANGLE_RAD = 1e-8  # below this the series of the SO(3) left Jacobian is exact to double precision
# Relative ridge on a block's Gram matrix before whitening: keeps the Cholesky factor defined for a
# block the data barely constrain, far below any information the data carry.
GRAM_REGULARISATION = 1e-12


@dataclass(frozen=True, slots=True, eq=False)
class _Terms:
    """Per-row values shared by the residuals and the Jacobian (face point or plane point rows)."""

    residuals: np.ndarray  # (N,) r, metres, corrected frame
    scales: np.ndarray  # (N,) s
    gains: np.ndarray  # (N,) 1 + field
    factors: np.ndarray  # (N,) s * (1 + field)
    rotated: np.ndarray  # (N, 3) R_c q
    normals: np.ndarray  # (N, 3) m = R_k n
    offsets: np.ndarray  # (N, 3) d = R_c q + t_c - t_k


def _by_run(values: np.ndarray, runs: Runs, matrices: np.ndarray) -> np.ndarray:
    """``values[rows] @ matrices[i]`` on the rows of every run ``i``: values (N, a), matrices (R, a, b)
    or (R, a); (N, b) or (N,). One product per run instead of a per-row gather of the matrices."""
    out = np.empty(values.shape[:1] + matrices.shape[2:])
    for rows, matrix in zip(runs.slices(), matrices, strict=True):
        np.matmul(values[rows], matrix, out=out[rows])
    return out


def _corrected_rotated(
    points: np.ndarray, basis: np.ndarray, runs: Runs, state: State
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scales ``s`` (N,), gains ``1 + field`` (N,), factors ``s * (1 + field)`` (N,) and ``R_c q``
    (N, 3), metres, of points (N, 3) in their camera's frame with the field's basis (N, K) at their
    pixels."""
    cameras = runs.camera
    scales = runs.spread(state.scales[cameras])
    gains = 1.0 + _by_run(basis, runs, state.fields[cameras])
    factors = scales * gains
    rotated = _by_run(points, runs, state.camera_rotations[cameras].transpose(0, 2, 1)) * factors[:, None]
    return scales, gains, factors, rotated


def _terms(problem: Problem, state: State) -> _Terms:
    runs = problem.point_runs
    scales, gains, factors, rotated = _corrected_rotated(problem.points, problem.basis, runs, state)
    shift = state.camera_translations[runs.camera] - state.cube_translations[runs.other]
    offsets = rotated + runs.spread(shift)
    normals = _by_run(problem.normals, runs, state.cube_rotations[runs.other].transpose(0, 2, 1))
    residuals = np.einsum("ni,ni->n", normals, offsets) - problem.half_edges
    return _Terms(residuals, scales, gains, factors, rotated, normals, offsets)


def _plane_terms(problem: Problem, state: State) -> _Terms:
    """The same per plane point: ``offsets`` holds ``R_c q + t_c`` (the point, reference frame), and
    residuals are unweighted (metres, corrected frame)."""
    runs = problem.plane_runs
    scales, gains, factors, rotated = _corrected_rotated(problem.plane_points, problem.plane_basis, runs, state)
    placed = rotated + runs.spread(state.camera_translations[runs.camera])
    normals = runs.spread(state.plane_normals[runs.other])
    residuals = np.einsum("ni,ni->n", normals, placed) - runs.spread(state.plane_offsets[runs.other])
    return _Terms(residuals, scales, gains, factors, rotated, normals, placed)


def _prior_entries(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Camera index and field term (F,) of each prior row."""
    cameras = np.flatnonzero(problem.field_free)
    return np.repeat(cameras, problem.terms), np.tile(np.arange(problem.terms), len(cameras))


@dataclass(frozen=True, slots=True, eq=False)
class Evaluation:
    """The problem at one parameter vector: its ``state`` and the terms of its face point rows
    (``points``) and plane point rows (``planes``), which the residuals and the Jacobian share."""

    state: State
    points: _Terms
    planes: _Terms


def evaluate(problem: Problem, layout: Layout, x: np.ndarray) -> Evaluation:
    """The :class:`Evaluation` at ``x``."""
    state = unpack(problem, layout, x)
    return Evaluation(state, _terms(problem, state), _plane_terms(problem, state))


def residual_vector(problem: Problem, layout: Layout, x: np.ndarray) -> np.ndarray:
    """Point residuals (N,) in sensor units (metres), plane point residuals (M,) weighted, then the
    field prior's rows (F,)."""
    return evaluation_residuals(problem, evaluate(problem, layout, x))


def evaluation_residuals(problem: Problem, evaluation: Evaluation) -> np.ndarray:
    cameras, fields = _prior_entries(problem)
    prior = problem.prior_weight * evaluation.state.fields[cameras, fields]
    points, planes = evaluation.points, evaluation.planes
    return np.concatenate(
        [points.residuals / points.factors, problem.plane_weights * planes.residuals / planes.factors, prior]
    )


def left_jacobians(rotvecs: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians (N, 3, 3) of rotation vectors (N, 3): ``exp(w + d) ~ exp(J_l(w) d) exp(w)``."""
    angles = np.linalg.norm(rotvecs, axis=1)[:, None, None]
    small = angles < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, angles)
    x, y, z = rotvecs.T
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    first = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)
    second = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    return np.eye(3) + first * k + second * (k @ k)


def _left_maps(rotvecs: np.ndarray, width: int) -> np.ndarray:
    """(B, width, width): the left Jacobian of each rotation vector (B, 3) on a block's first three
    entries, identity on the rest; carries a block's derivatives by a turn to those by its unknowns."""
    maps = np.broadcast_to(np.eye(width), (len(rotvecs), width, width)).copy()
    maps[:, :3, :3] = left_jacobians(rotvecs)
    return maps


def _plane_maps(problem: Problem, state: State) -> np.ndarray:
    """(S, 4, 3): a plane's turn (3) to its two tangent parameters (``J_l T``), its offset to itself."""
    maps = np.zeros((len(problem.plane_offsets), PLANE_PARAMS + 1, PLANE_PARAMS))
    maps[:, :3, :PLANE_TANGENTS] = left_jacobians(state.plane_rotvecs) @ problem.plane_tangents
    maps[:, 3, PLANE_TANGENTS] = 1.0
    return maps


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products (N, 3) of a and b (N, 3); np.cross's generality (moved axes, copies)
    costs twice this on long arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True, slots=True, eq=False)
class _Derivatives:
    """Derivatives of the (weighted) residuals ``rho`` of some rows, before the left Jacobians and
    the whitening: by their camera's turn (N, 3), translation (N, 3) and scale (N,), by its field
    coefficient ``j`` as ``field * basis[:, j]`` ((N,), (N, K)); ``other``: by their cube's turn
    and translation (N, 6), or by their plane's turn and offset (N, 4)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    field: np.ndarray
    basis: np.ndarray
    other: np.ndarray

    def camera(self, rows: slice) -> np.ndarray:
        """The camera block's derivatives (rows, 7 + K): rotation, translation, scale, field terms."""
        return np.column_stack(
            [self.rotation[rows], self.translation[rows], self.scale[rows], self.basis[rows] * self.field[rows, None]]
        )


def _camera_derivatives(
    terms: _Terms, weights: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The camera's part of :class:`_Derivatives` for rows ``weights * r / (s * (1 + field))``."""
    inverse = (weights / terms.factors)[:, None]
    # d rho / d s and d rho / d c_j share  w = m . R_c q - r  (rho as in the package docstring).
    shared = (np.einsum("ni,ni->n", terms.normals, terms.rotated) - terms.residuals) * weights
    return (
        _cross(terms.rotated, terms.normals) * inverse,
        terms.normals * inverse,
        shared / (terms.scales**2 * terms.gains),
        shared / (terms.scales * terms.gains**2),
    )


def _point_derivatives(problem: Problem, terms: _Terms) -> _Derivatives:
    rotation, translation, scale, field = _camera_derivatives(terms, 1.0)
    cube = np.column_stack([_cross(terms.normals, terms.offsets) / terms.factors[:, None], -translation])
    return _Derivatives(rotation, translation, scale, field, problem.basis, cube)


def _plane_derivatives(problem: Problem, terms: _Terms) -> _Derivatives:
    rotation, translation, scale, field = _camera_derivatives(terms, problem.plane_weights)
    inverse = problem.plane_weights / terms.factors
    # A turn w of the normal moves it by  dn = w x n,  so  d r / d w = n x p  with p the placed point;
    # the plane's map carries the turn to the tangent parameters a (w = J_l T da, see _plane_maps).
    plane = np.column_stack([_cross(terms.normals, terms.offsets) * inverse[:, None], -inverse])
    return _Derivatives(rotation, translation, scale, field, problem.plane_basis, plane)


@dataclass(frozen=True, slots=True, eq=False)
class Preconditioner:
    """A block-diagonal change of variables ``x = x0 + B z`` that whitens each camera and cube block.

    ``camera`` (C, 7 + K, 7 + K), ``cube`` (P, 6, 6) and ``plane`` (S, 3, 3) padded blocks (zero
    where not free); ``matrix`` the sparse B (size, size). Within a camera the scale, the field and the pose are
    strongly correlated (a field term over a small patch of the image looks like the scale plus a
    tilt); whitening them keeps the normal equations well conditioned (and the inner iterations of
    the finite-difference check's iterative solver few). A block-diagonal B keeps the Jacobian's
    sparsity pattern.
    """

    camera: np.ndarray
    cube: np.ndarray
    plane: np.ndarray
    matrix: csr_matrix


def identity_preconditioner(problem: Problem, layout: Layout) -> Preconditioner:
    """No change of variables: Jacobians with respect to ``x`` itself."""
    width = layout.camera_columns.shape[1]
    valid = layout.camera_valid
    camera = np.eye(width)[None] * (valid[:, :, None] & valid[:, None, :])
    cube = np.broadcast_to(np.eye(POSE_PARAMS), (len(problem.positions), POSE_PARAMS, POSE_PARAMS))
    plane = np.broadcast_to(np.eye(PLANE_PARAMS), (len(problem.plane_offsets), PLANE_PARAMS, PLANE_PARAMS))
    return Preconditioner(camera, cube, plane, identity(layout.size, format="csr"))


def _whitening(gram: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``L^-T`` on the valid entries of ``gram = L L^T`` (zero elsewhere), so that ``B^T gram B = I``."""
    block = np.zeros_like(gram)
    sub = gram[np.ix_(valid, valid)]
    sub = sub + np.eye(len(sub)) * max(float(np.trace(sub)), 1.0) * GRAM_REGULARISATION
    block[np.ix_(valid, valid)] = np.linalg.inv(np.linalg.cholesky(sub)).T
    return block


def _block_matrix(blocks: Sequence[tuple[np.ndarray, np.ndarray]], size: int) -> csr_matrix:
    """Sparse (size, size) matrix from (columns, square block) pairs on the diagonal."""
    rows = [np.repeat(columns, len(columns)) for columns, _ in blocks]
    cols = [np.tile(columns, len(columns)) for columns, _ in blocks]
    data = [block.ravel() for _, block in blocks]
    return coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size)).tocsr()


def _sandwich(grams: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """``M^T G M`` per block: the Gram matrix of derivatives carried through their maps ``M``."""
    return maps.transpose(0, 2, 1) @ grams @ maps


def make_preconditioner(problem: Problem, layout: Layout, x: np.ndarray) -> Preconditioner:
    """Whitening blocks from the Jacobian at ``x`` (see :class:`Preconditioner`)."""
    evaluation = evaluate(problem, layout, x)
    state = evaluation.state
    valid = layout.camera_valid
    width = valid.shape[1]
    cameras, positions, planes = len(problem.serials), len(problem.positions), len(problem.plane_offsets)
    camera_grams = np.zeros((cameras, width, width))
    cube_grams = np.zeros((positions, POSE_PARAMS, POSE_PARAMS))
    plane_grams = np.zeros((planes, PLANE_PARAMS + 1, PLANE_PARAMS + 1))
    for runs, derivatives, other_grams in (
        (problem.point_runs, _point_derivatives(problem, evaluation.points), cube_grams),
        (problem.plane_runs, _plane_derivatives(problem, evaluation.planes), plane_grams),
    ):
        for rows, camera, other in runs:
            features, others = derivatives.camera(rows), derivatives.other[rows]
            camera_grams[camera] += features.T @ features
            other_grams[other] += others.T @ others
    camera_grams = _sandwich(camera_grams, _left_maps(state.camera_rotvecs, width))
    camera_grams[:, CAMERA_FIXED:, CAMERA_FIXED:] += problem.prior_weight**2 * np.eye(problem.terms)
    cube_grams = _sandwich(cube_grams, _left_maps(state.cube_rotvecs, POSE_PARAMS))
    plane_grams = _sandwich(plane_grams, _plane_maps(problem, state))
    camera = np.array([_whitening(gram, free) for gram, free in zip(camera_grams, valid, strict=True)])
    cube, plane = np.zeros_like(cube_grams), np.zeros_like(plane_grams)
    for whitened, grams in ((cube, cube_grams), (plane, plane_grams)):
        for k, gram in enumerate(grams):
            whitened[k] = _whitening(gram, np.ones(len(gram), dtype=bool))
    blocks = [(layout.camera_columns[c][valid[c]], camera[c][np.ix_(valid[c], valid[c])]) for c in range(cameras)]
    blocks += [(layout.cube_columns[k], cube[k]) for k in range(positions)]
    blocks += [(layout.plane_columns[j], plane[j]) for j in range(planes)]
    return Preconditioner(camera, cube, plane, _block_matrix(blocks, layout.size))


def row_groups(problem: Problem, layout: Layout) -> list[tuple[slice, np.ndarray]]:
    """Every group of consecutive rows of the Jacobian that share their columns, with those columns:
    each run of point rows (its camera's free entries, then its cube's six), each run of plane
    point rows (its camera's, then its plane's three), and each camera's prior rows (its camera's
    whole block, because the preconditioner mixes a camera's entries). In row order."""
    camera_columns = [columns[free] for columns, free in zip(layout.camera_columns, layout.camera_valid, strict=True)]
    groups = []
    start = 0
    for runs, other_columns in ((problem.point_runs, layout.cube_columns), (problem.plane_runs, layout.plane_columns)):
        for rows, camera, other in runs:
            columns = np.concatenate([camera_columns[camera], other_columns[other]])
            groups.append((slice(start + rows.start, start + rows.stop), columns))
        start += int(runs.bounds[-1])
    for camera in np.flatnonzero(problem.field_free).tolist():
        groups.append((slice(start, start + problem.terms), camera_columns[camera]))
        start += problem.terms
    return groups


def jacobian_blocks(
    problem: Problem, layout: Layout, evaluation: Evaluation, precondition: Preconditioner
) -> Iterator[np.ndarray]:
    """The Jacobian of the residuals at ``evaluation`` with respect to ``z`` of ``precondition``
    (``x = x0 + B z``), group by group of :func:`row_groups`: (rows, columns) dense each."""
    state = evaluation.state
    valid = layout.camera_valid
    # A block's left Jacobian and its whitening fold into one small map, applied once per run.
    camera_maps = [
        block[:, free]
        for block, free in zip(
            _left_maps(state.camera_rotvecs, valid.shape[1]) @ precondition.camera, valid, strict=True
        )
    ]
    for runs, derivatives, maps in (
        (
            problem.point_runs,
            _point_derivatives(problem, evaluation.points),
            _left_maps(state.cube_rotvecs, POSE_PARAMS) @ precondition.cube,
        ),
        (
            problem.plane_runs,
            _plane_derivatives(problem, evaluation.planes),
            _plane_maps(problem, state) @ precondition.plane,
        ),
    ):
        for rows, camera, other in runs:
            yield np.hstack([derivatives.camera(rows) @ camera_maps[camera], derivatives.other[rows] @ maps[other]])
    for camera in np.flatnonzero(problem.field_free).tolist():
        yield problem.prior_weight * precondition.camera[camera, CAMERA_FIXED:][:, valid[camera]]


@dataclass(frozen=True, slots=True, eq=False)
class Sparsity:
    """The Jacobian's fixed CSR structure ``indptr``, ``indices``: the rows of :func:`row_groups`."""

    indptr: np.ndarray
    indices: np.ndarray


def make_sparsity(problem: Problem, layout: Layout) -> Sparsity:
    """The CSR structure shared by every Jacobian of this problem (with or without preconditioner)."""
    groups = row_groups(problem, layout)
    empty = np.empty(0, dtype=np.int64)
    counts = np.concatenate([empty, *(np.full(rows.stop - rows.start, len(columns)) for rows, columns in groups)])
    indices = np.concatenate([empty, *(np.tile(columns, rows.stop - rows.start) for rows, columns in groups)])
    indptr = np.concatenate([[0], np.cumsum(counts)])
    # scipy picks the index type once (32 bits where it fits); every Jacobian reuses these arrays uncopied.
    pattern = csr_matrix((np.ones(len(indices)), indices, indptr), shape=(len(counts), layout.size))
    return Sparsity(pattern.indptr, pattern.indices)


def jacobian_matrix(
    problem: Problem,
    layout: Layout,
    sparsity: Sparsity,
    x: np.ndarray,
    preconditioner: Preconditioner | None = None,
) -> csr_matrix:
    """The analytic Jacobian of :func:`residual_vector` at ``x``, sparse (N + M + F, size).

    With a ``preconditioner`` it is the Jacobian with respect to ``z``, where ``x = x0 + B z``.
    """
    precondition = preconditioner or identity_preconditioner(problem, layout)
    data = np.empty(len(sparsity.indices))
    blocks = jacobian_blocks(problem, layout, evaluate(problem, layout, x), precondition)
    for (rows, _), block in zip(row_groups(problem, layout), blocks, strict=True):
        data[sparsity.indptr[rows.start] : sparsity.indptr[rows.stop]] = block.ravel()
    return csr_matrix((data, sparsity.indices, sparsity.indptr), shape=(len(sparsity.indptr) - 1, layout.size))


def sparsity_pattern(layout: Layout, sparsity: Sparsity) -> csr_matrix:
    """The Jacobian's non-zero pattern, for finite differences with ``jac_sparsity``."""
    shape = (len(sparsity.indptr) - 1, layout.size)
    return csr_matrix((np.ones(len(sparsity.indices)), sparsity.indices, sparsity.indptr), shape=shape)

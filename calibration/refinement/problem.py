"""Problem assembly: the unknowns, their layout, and the rows of face points and scene-plane points."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.linalg import null_space

from calibration.camera_model import Intrinsics
from calibration.cube_symmetry import cube_rotations
from calibration.depth_model import DepthCorrection, exp_so3, field_basis, field_terms, normalised_pixels
from calibration.errors import CalibrationError
from calibration.observation import CubeObservation
from calibration.refinement.params import RefinementParams
from calibration.scene_planes import ScenePlane, fit_plane, group_planes, pixel_uv
from calibration.transforms import apply_transform

POSE_PARAMS = 6  # rotation vector (rad) then translation (m)
CAMERA_FIXED = 7  # a camera block's entries before its field: rotation (3), translation (3), scale (1)
SCALE_ENTRY = 6  # index of the scale within a camera block
PLANE_PARAMS = 3  # a shared plane's unknowns: two tangent turns of its normal (rad), then its offset (m)
PLANE_TANGENTS = 2
MAX_OUTLINE_WEIGHT = 10.0  # an outline counts at most like a point with a tenth of a point's noise
# Two side faces cannot tell a vertical depth gradient from a pitch of the camera (both tilt them
# alike; only a third face shears differently), so a camera whose views are all partial keeps a
# rigid pose and a scale: a free field there traded against its rotation (0.09 deg worse).
MIN_COMPLETE_FOR_FIELD = 2


@dataclass(frozen=True, slots=True, eq=False)
class CameraState:
    """A camera's estimate: ``T_reference_from_camera`` (4, 4) and its depth correction."""

    T_reference_from_camera: np.ndarray
    correction: DepthCorrection


@dataclass(frozen=True, slots=True, eq=False)
class Runs:
    """Runs of consecutive rows that meet the same parameter blocks: one camera, and one position
    (face point rows) or one shared plane (plane point rows).

    Run ``i`` holds rows ``bounds[i]:bounds[i + 1]`` (``bounds`` (R + 1,)) of camera ``camera[i]``
    and position or plane ``other[i]`` (R,). Within a run every rotation, left Jacobian and
    whitening block is the same, so each applies as one matrix product per run, not a gather per
    row; :func:`build_problem` keeps each observation's points, and each camera's points of one
    plane, together, so there are about as many runs as observations.
    """

    bounds: np.ndarray
    camera: np.ndarray
    other: np.ndarray

    def slices(self) -> list[slice]:
        """The rows of every run."""
        return [slice(start, stop) for start, stop in pairwise(self.bounds.tolist())]

    def __iter__(self) -> Iterator[tuple[slice, int, int]]:
        """The rows, camera and position or plane of every run."""
        return zip(self.slices(), self.camera.tolist(), self.other.tolist(), strict=True)

    def spread(self, values: np.ndarray) -> np.ndarray:
        """Per-run values (R, ...) repeated onto the runs' rows (N, ...)."""
        return np.repeat(values, np.diff(self.bounds), axis=0)


def find_runs(camera: np.ndarray, other: np.ndarray) -> Runs:
    """The :class:`Runs` of rows with camera ``camera`` (N,) and position or plane ``other`` (N,)."""
    change = (np.diff(camera) != 0) | (np.diff(other) != 0)
    starts = np.flatnonzero(np.concatenate([[len(camera) > 0], change]))
    return Runs(np.append(starts, len(camera)), camera[starts], other[starts])


@dataclass(frozen=True, slots=True, eq=False)
class Problem:
    """One least-squares problem, flattened for vectorised residuals.

    Cameras ``serials`` (index 0 is the booth reference, fixed) with their depth image sizes
    ``image_sizes`` ((width, height), (0, 0) without intrinsics); ``positions``; the used
    ``observations`` with their camera and position index ``obs_camera``, ``obs_position`` (O,).
    Per point (N,): ``points`` (N, 3) metres in the camera frame, ``normals`` (N, 3) its face's
    normal in the common cube labelling (a two-face view's last row is its outline, see
    :func:`outline_row`: the edge axis, scaled by its weight), ``half_edges`` (N,) metres, ``owner`` (N,) observation
    index, ``basis`` (N, K) the field's basis (zeros without intrinsics). ``field_free`` (C,) bool:
    whose field is solved. Starting values: ``camera_poses`` (C, 4, 4), ``cube_poses`` (P, 4, 4)
    ``T_reference_from_cube``, ``scales`` (C,), ``fields`` (C, K). ``prior_weight`` (metres) turns
    a field coefficient into its prior residual.

    Shared planes (S of them, seen by ``plane_serials``): starting ``plane_normals`` (S, 3) unit and
    ``plane_offsets`` (S,) metres in the reference frame, ``plane_tangents`` (S, 3, 2) the fixed
    directions the normal turns about. Per plane point (M,): ``plane_points`` (M, 3) metres in its
    camera's frame, ``plane_camera`` / ``plane_index`` (M,) its camera and plane, ``plane_weights``
    (M,) and ``plane_basis`` (M, K) the field's basis at its pixel. ``point_runs`` and
    ``plane_runs``: the point rows' and plane point rows' :class:`Runs`.
    """

    serials: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    positions: tuple[str, ...]
    observations: tuple[CubeObservation, ...]
    obs_camera: np.ndarray
    obs_position: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    half_edges: np.ndarray
    owner: np.ndarray
    basis: np.ndarray
    field_free: np.ndarray
    camera_poses: np.ndarray
    cube_poses: np.ndarray
    scales: np.ndarray
    fields: np.ndarray
    prior_weight: float
    field_order: int
    plane_serials: tuple[tuple[str, ...], ...]
    plane_normals: np.ndarray
    plane_offsets: np.ndarray
    plane_tangents: np.ndarray
    plane_points: np.ndarray
    plane_camera: np.ndarray
    plane_index: np.ndarray
    plane_weights: np.ndarray
    plane_basis: np.ndarray
    point_runs: Runs
    plane_runs: Runs

    @property
    def point_camera(self) -> np.ndarray:
        """Camera index (N,) of every point."""
        return self.obs_camera[self.owner]

    @property
    def point_position(self) -> np.ndarray:
        """Position index (N,) of every point."""
        return self.obs_position[self.owner]

    @property
    def terms(self) -> int:
        """Number K of field terms per camera."""
        return self.basis.shape[1]


@dataclass(frozen=True, slots=True, eq=False)
class Layout:
    """Where each unknown sits in the parameter vector.

    A camera's block is contiguous: pose (6, not for the reference), scale (1), field (K, if free).
    ``camera_columns`` (C, 7 + K) gives the column of each of a camera's padded entries (rotation,
    translation, scale, field terms), -1 where not free; ``cube_columns`` (P, 6) likewise for the
    cube poses, which follow the cameras, and ``plane_columns`` (S, 3) for the shared planes last.
    """

    camera_columns: np.ndarray
    cube_columns: np.ndarray
    plane_columns: np.ndarray
    size: int

    @property
    def camera_valid(self) -> np.ndarray:
        """(C, 7 + K) bool: which padded camera entries are free."""
        return self.camera_columns >= 0


def make_layout(problem: Problem) -> Layout:
    """The parameter layout (see :class:`Layout`)."""
    valid = np.ones((len(problem.serials), CAMERA_FIXED + problem.terms), dtype=bool)
    valid[0, :POSE_PARAMS] = False  # the reference camera's frame is the reference frame
    valid[:, CAMERA_FIXED:] = problem.field_free[:, None]
    # A camera without observations (only ever the reference) has nothing to fix its scale.
    valid[:, SCALE_ENTRY] = np.bincount(problem.obs_camera, minlength=len(problem.serials)) > 0
    columns = np.where(valid, np.cumsum(valid).reshape(valid.shape) - 1, -1)
    start = int(valid.sum())
    cube_columns = start + np.arange(len(problem.positions) * POSE_PARAMS).reshape(-1, POSE_PARAMS)
    start += cube_columns.size
    plane_columns = start + np.arange(len(problem.plane_offsets) * PLANE_PARAMS).reshape(-1, PLANE_PARAMS)
    return Layout(columns, cube_columns, plane_columns, start + plane_columns.size)


def _padded_start(problem: Problem, layout: Layout) -> np.ndarray:
    padded = np.zeros(layout.camera_columns.shape)
    padded[:, SCALE_ENTRY] = problem.scales
    padded[:, CAMERA_FIXED:] = problem.fields
    return padded


def initial_vector(problem: Problem, layout: Layout) -> np.ndarray:
    """Start: zero pose perturbations, the starting scales and fields."""
    x = np.zeros(layout.size)
    x[layout.camera_columns[layout.camera_valid]] = _padded_start(problem, layout)[layout.camera_valid]
    return x


@dataclass(frozen=True, slots=True, eq=False)
class State:
    """What a parameter vector means: rotation vectors and rotations (C or P, 3 / 3x3), translations
    (metres), scales (C,) and fields (C, K); the shared planes' turns (S, 3) (rotation vectors of
    their normals), unit normals (S, 3) and offsets (S,) metres."""

    camera_rotvecs: np.ndarray
    camera_rotations: np.ndarray
    camera_translations: np.ndarray
    cube_rotvecs: np.ndarray
    cube_rotations: np.ndarray
    cube_translations: np.ndarray
    scales: np.ndarray
    fields: np.ndarray
    plane_rotvecs: np.ndarray
    plane_normals: np.ndarray
    plane_offsets: np.ndarray


def unpack(problem: Problem, layout: Layout, x: np.ndarray) -> State:
    """The state at ``x``; rotations are left perturbations ``exp(w) R0`` of the starting ones, and
    a plane's normal is its starting one turned by ``exp(T a)`` (``T`` its two tangents)."""
    padded = _padded_start(problem, layout)
    padded[:, :POSE_PARAMS] = 0.0
    padded[layout.camera_valid] = x[layout.camera_columns[layout.camera_valid]]
    cube = x[layout.cube_columns]
    plane = x[layout.plane_columns]
    plane_rotvecs = np.einsum("sij,sj->si", problem.plane_tangents, plane[:, :PLANE_TANGENTS])
    return State(
        camera_rotvecs=padded[:, :3],
        camera_rotations=exp_so3(padded[:, :3]) @ problem.camera_poses[:, :3, :3],
        camera_translations=problem.camera_poses[:, :3, 3] + padded[:, 3:POSE_PARAMS],
        cube_rotvecs=cube[:, :3],
        cube_rotations=exp_so3(cube[:, :3]) @ problem.cube_poses[:, :3, :3],
        cube_translations=problem.cube_poses[:, :3, 3] + cube[:, 3:],
        scales=padded[:, SCALE_ENTRY],
        fields=padded[:, CAMERA_FIXED:],
        plane_rotvecs=plane_rotvecs,
        plane_normals=np.einsum("sij,sj->si", exp_so3(plane_rotvecs), problem.plane_normals),
        plane_offsets=problem.plane_offsets + plane[:, PLANE_TANGENTS],
    )


def _subsample(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


@dataclass(frozen=True, slots=True, eq=False)
class _PlaneRows:
    """The shared planes of a problem and their points (see :class:`Problem`)."""

    serials: tuple[tuple[str, ...], ...]
    normals: np.ndarray
    offsets: np.ndarray
    tangents: np.ndarray
    points: np.ndarray
    camera: np.ndarray
    index: np.ndarray
    weights: np.ndarray
    basis: np.ndarray


def _plane_rows(
    used: Sequence[CubeObservation],
    serials: Sequence[str],
    free: np.ndarray,
    cameras: Mapping[str, CameraState],
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics],
    rng: np.random.Generator,
) -> _PlaneRows:
    """Group the observations' scene planes across cameras (starting poses and corrections) and
    gather each camera's points of each shared plane; the plane starts as the fit to all of them.

    Only cameras whose field is ``free`` (C,) take part: the planes are there to pin the field
    where the cube never was; a rigid camera's planes would carry its unmodelled field (a
    millimetre or more bow over a wall) into its pose.
    """
    terms = len(field_terms(params.field_order))
    with_field = {serial for serial, is_free in zip(serials, free, strict=True) if is_free}
    own: dict[str, list[ScenePlane]] = {}
    if params.scene_planes:
        for observation in used:
            if observation.serial in with_field:
                own.setdefault(observation.serial, []).extend(observation.scene_planes)
    poses = {serial: cameras[serial].T_reference_from_camera for serial in own}
    groups = group_planes(own, poses, {serial: cameras[serial].correction.scale for serial in own})
    camera_index = {serial: i for i, serial in enumerate(serials)}
    members, normals, offsets, tangents = [], [], [], []
    points, camera, index, weights, basis = [], [], [], [], []
    for j, group in enumerate(groups):
        placed, centres = [], []
        for serial, planes in sorted(group.items()):
            chosen = _subsample(np.arange(sum(len(plane.points) for plane in planes)), params.max_points_per_plane, rng)
            sample = np.concatenate([plane.points for plane in planes])[chosen]
            pixels = np.concatenate([plane.pixels for plane in planes])[chosen]
            counts = np.array([plane.inliers for plane in planes], dtype=np.float64)
            rms = float(np.sqrt(np.sum(counts * np.array([plane.rms_m for plane in planes]) ** 2) / counts.sum()))
            camera_intrinsics = intrinsics.get(serial)
            uv = None if camera_intrinsics is None else pixel_uv(pixels, camera_intrinsics)
            points.append(sample)
            camera.append(np.full(len(sample), camera_index[serial]))
            index.append(np.full(len(sample), j))
            # Stereo depth noise grows with depth squared: sigma = a z^2, a from the plane's own scatter.
            depth_sq = sample[:, 2] ** 2
            noise = rms / np.sqrt(np.mean(depth_sq**2)) * depth_sq
            weights.append(np.minimum(1.0, params.point_sigma_m / np.maximum(noise, np.finfo(float).tiny)))
            basis.append(np.zeros((len(sample), terms)) if uv is None else field_basis(uv, params.field_order))
            factors = cameras[serial].correction.factors(uv) if uv is not None else cameras[serial].correction.scale
            pose = poses[serial]
            placed.append(apply_transform(pose, sample * np.reshape(factors, (-1, 1))))
            centres.append(pose[:3, 3])
        normal, offset, _ = fit_plane(np.concatenate(placed), np.mean(centres, axis=0))
        members.append(tuple(sorted(group)))
        normals.append(normal)
        offsets.append(offset)
        tangents.append(null_space(normal[None, :]))
    return _PlaneRows(
        serials=tuple(members),
        normals=np.array(normals).reshape(-1, 3),
        offsets=np.array(offsets, dtype=np.float64),
        tangents=np.array(tangents).reshape(-1, 3, PLANE_TANGENTS),
        points=np.concatenate(points) if points else np.empty((0, 3)),
        camera=np.concatenate(camera).astype(np.int64) if camera else np.empty(0, dtype=np.int64),
        index=np.concatenate(index).astype(np.int64) if index else np.empty(0, dtype=np.int64),
        weights=np.concatenate(weights) if weights else np.empty(0),
        basis=np.concatenate(basis) if basis else np.empty((0, terms)),
    )


def outline_row(
    observation: CubeObservation, symmetry: np.ndarray, params: RefinementParams
) -> tuple[np.ndarray, np.ndarray] | None:
    """A two-face view's one constraint its planes cannot give, as a face point row: (1, 3) point
    and (1, 3) normal, or None for other views.

    The planes of two faces leave the cube's centre free along their shared edge (the
    observation's +z, ``S^T e_z = S[2]`` in the common labelling, ``symmetry`` the (3, 3) ``S``);
    the outline fixed it (``calibration.cube_fit``). So the observed centre is a "point" whose
    "normal" is that edge axis, with no half edge: its residual is the distance along the edge from
    the model cube's centre, depth-corrected like any point. The normal's length weighs the row
    as ``point_sigma_m / edge_centre_sigma_m`` (the residuals are linear in it).
    """
    if observation.complete or not observation.pose_known:
        return None
    weight = params.point_sigma_m / max(observation.edge_centre_sigma_m, params.point_sigma_m / MAX_OUTLINE_WEIGHT)
    return observation.camera_from_cube[None, :3, 3], (symmetry[2] * weight)[None]


def build_problem(
    observations: Sequence[CubeObservation],
    cameras: Mapping[str, CameraState],
    cube_poses: Mapping[str, np.ndarray],
    symmetries: Mapping[tuple[str, str], int],
    reference: str,
    params: RefinementParams,
    intrinsics: Mapping[str, Intrinsics] | None = None,
    field_cameras: frozenset[str] | None = None,
) -> Problem:
    """The problem over the ``observations`` of cameras in ``cameras`` at positions in ``cube_poses``.

    ``cameras`` and ``cube_poses`` (4, 4 ``T_reference_from_cube`` in the common labelling) are the
    starting values; ``symmetries`` maps ``(serial, position)`` to its index (see
    ``ResolvedSymmetry``); observations without one are left out. ``field_cameras``: whose field may
    be free (default: all), subject to ``params`` and to having ``intrinsics`` (serial -> depth
    intrinsics). With ``params.scene_planes`` the scene planes of the cameras with a free field
    become shared planes (see :func:`_plane_rows`).
    """
    intrinsics = intrinsics or {}
    if reference not in cameras:
        raise CalibrationError(f"the reference camera {reference} has no starting pose")
    used = [
        o
        for o in observations
        if o.serial in cameras and o.position in cube_poses and (o.serial, o.position) in symmetries
    ]
    serials = (reference, *sorted({o.serial for o in used} - {reference}))
    positions = tuple(sorted({o.position for o in used}))
    camera_index = {serial: i for i, serial in enumerate(serials)}
    position_index = {position: i for i, position in enumerate(positions)}
    terms = len(field_terms(params.field_order))
    rng = np.random.default_rng(params.seed)
    points, normals, half_edges, owner, basis = [], [], [], [], []
    for index, observation in enumerate(used):
        rotation = cube_rotations()[symmetries[(observation.serial, observation.position)]]
        camera_intrinsics = intrinsics.get(observation.serial)
        for face_index, face in enumerate(observation.faces):
            sample = _subsample(face.points, params.max_points_per_face, rng)
            points.append(sample)
            # Face +k of the observation's labelling has normal S^T e_k = S[k] in the common labelling.
            normals.append(np.broadcast_to(rotation[face_index], sample.shape))
            half_edges.append(np.full(len(sample), observation.edge_m / 2))
            owner.append(np.full(len(sample), index))
            basis.append(
                np.zeros((len(sample), terms))
                if camera_intrinsics is None
                else field_basis(normalised_pixels(camera_intrinsics, sample), params.field_order)
            )
        outline = outline_row(observation, rotation, params)
        if outline is not None:  # a two-face view's centre along its edge: one more row of its run
            points.append(outline[0])
            normals.append(outline[1])
            half_edges.append(np.zeros(1))
            owner.append(np.full(1, index))
            basis.append(
                np.zeros((1, terms))
                if camera_intrinsics is None
                else field_basis(normalised_pixels(camera_intrinsics, outline[0]), params.field_order)
            )
    counts = {serial: sum(o.serial == serial for o in used) for serial in serials}
    complete = {serial: sum(o.serial == serial and o.complete for o in used) for serial in serials}
    free = np.array(
        [
            params.depth_self_calibration
            and serial in intrinsics
            and counts[serial] >= params.min_field_observations
            and complete[serial] >= MIN_COMPLETE_FOR_FIELD
            and (field_cameras is None or serial in field_cameras)
            for serial in serials
        ],
        dtype=bool,
    )
    fields = np.zeros((len(serials), terms))
    for i, serial in enumerate(serials):
        correction = cameras[serial].correction
        if free[i] and len(correction.coeffs) == terms:
            fields[i] = correction.coeffs
    sizes = tuple((intrinsics[s].width, intrinsics[s].height) if s in intrinsics else (0, 0) for s in serials)
    planes = _plane_rows(used, serials, free, cameras, params, intrinsics, rng)
    obs_camera = np.array([camera_index[o.serial] for o in used], dtype=np.int64)
    obs_position = np.array([position_index[o.position] for o in used], dtype=np.int64)
    owner = np.concatenate(owner).astype(np.int64) if used else np.empty(0, dtype=np.int64)
    return Problem(
        serials=serials,
        image_sizes=sizes,
        positions=positions,
        observations=tuple(used),
        obs_camera=obs_camera,
        obs_position=obs_position,
        points=np.concatenate(points) if used else np.empty((0, 3)),
        normals=np.concatenate(normals) if used else np.empty((0, 3)),
        half_edges=np.concatenate(half_edges) if used else np.empty(0),
        owner=owner,
        basis=np.concatenate(basis) if used else np.empty((0, terms)),
        field_free=free,
        camera_poses=np.array([cameras[s].T_reference_from_camera for s in serials]),
        cube_poses=np.array([cube_poses[p] for p in positions]) if positions else np.empty((0, 4, 4)),
        scales=np.array([cameras[s].correction.scale for s in serials]),
        fields=fields,
        prior_weight=params.point_sigma_m / params.field_prior_rms,
        field_order=params.field_order,
        plane_serials=planes.serials,
        plane_normals=planes.normals,
        plane_offsets=planes.offsets,
        plane_tangents=planes.tangents,
        plane_points=planes.points,
        plane_camera=planes.camera,
        plane_index=planes.index,
        plane_weights=planes.weights,
        plane_basis=planes.basis,
        point_runs=find_runs(obs_camera[owner], obs_position[owner]),
        plane_runs=find_runs(planes.camera, planes.index),
    )

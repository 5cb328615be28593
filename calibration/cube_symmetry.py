"""The cube's 24 rotational symmetries, and finding the one that makes cameras' cube poses agree.

Each camera labels the three faces it sees +x, +y, +z, so its ``camera_from_cube`` is known only up
to ``camera_from_cube @ S`` for a cube rotation ``S``. For cameras A and B at one position the
candidate relative poses are ``A_from_cube @ S @ inv(B_from_cube)`` for the 24 ``S``; the true one
is the candidate that recurs at every shared position, because the cube sits at a different place
and yaw each time. (Positions that differ only by height and yaw about one vertical line leave a
90 degree ambiguity about that line: :func:`consistent_relative_pose` reports it.)

Convention: a symmetry index ``k`` for an observation means ``camera_from_cube @ S_k`` is the pose
in the common labelling, where ``S_k = cube_rotations()[k]`` acts in the cube frame.

Partial observations (one or two faces, see ``calibration.observation``) have the same 24-fold
ambiguity. A two-face pose is measured in all but one direction, which the outline gives, so it
takes part in the consistency search like a full one. A one-face pose is right only in its face's
normal: its symmetry is resolved against a cube pose other cameras fixed (:func:`resolve_against`),
which names the face correctly however its placeholder turns about that normal, since any turn
below 45 deg leaves the face's own symmetries nearest.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np

from calibration.errors import CalibrationError
from calibration.observation import FACE_NORMALS_CUBE, CubeObservation
from calibration.transforms import invert_transform

SYMMETRY_COUNT = 24
# Distinct cube symmetries differ by at least 90 deg, so a rotation within 45 deg of one of them
# names it unambiguously, and two hypotheses further apart than this are genuinely different.
AMBIGUITY_ANGLE_RAD = np.pi / 4


@cache
def _rotations() -> np.ndarray:
    matrices = []
    for permutation in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            matrix = np.zeros((3, 3))
            matrix[[0, 1, 2], permutation] = signs
            if np.linalg.det(matrix) > 0:
                matrices.append(matrix)
    rotations = np.array(matrices)
    rotations.flags.writeable = False
    return rotations


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations (24, 3, 3) that map an axis-aligned cube onto itself.

    Signed permutation matrices with determinant +1; index 0 is the identity. Read-only.
    """
    return _rotations()


def symmetry_transforms() -> np.ndarray:
    """The 24 cube rotations as (24, 4, 4) transforms about the cube's centre."""
    transforms = np.tile(np.eye(4), (SYMMETRY_COUNT, 1, 1))
    transforms[:, :3, :3] = cube_rotations()
    return transforms


def nearest_symmetry(rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cube rotation closest to each of (..., 3, 3) rotations.

    Returns the indices (...) into :func:`cube_rotations` and the remaining angle (...) in radians
    between each input and its nearest symmetry.
    """
    # trace(S^T M) = 1 + 2 cos(angle of S^T M), so the largest trace is the smallest angle.
    traces = np.einsum("kij,...ij->...k", cube_rotations(), rotations)
    indices = traces.argmax(axis=-1)
    best = np.take_along_axis(traces, indices[..., None], axis=-1)[..., 0]
    return indices, np.arccos(np.clip((best - 1.0) / 2.0, -1.0, 1.0))


def relative_pose_candidates(a_from_cube: np.ndarray, b_from_cube: np.ndarray) -> np.ndarray:
    """The 24 candidates (24, 4, 4) for ``a_from_b`` from one position's two cube poses (4, 4)."""
    return a_from_cube @ symmetry_transforms() @ invert_transform(b_from_cube)


def score_relative_pose(
    a_from_b: np.ndarray, a_from_cubes: np.ndarray, b_from_cubes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How well hypotheses ``a_from_b`` explain each position, each with its best symmetry.

    ``a_from_b`` (..., 4, 4) hypotheses; ``a_from_cubes``, ``b_from_cubes`` (P, 4, 4) both cameras'
    cube poses at P shared positions. Returns, per hypothesis and position (..., P): the symmetry
    index ``k`` with ``a_from_cube @ S_k ~ a_from_b @ b_from_cube``, the cube-centre distance in
    metres and the remaining rotation angle in radians.
    """
    predicted = a_from_b[..., None, :, :] @ b_from_cubes
    mismatch = np.swapaxes(a_from_cubes[..., :3, :3], -1, -2) @ predicted[..., :3, :3]
    indices, angles = nearest_symmetry(mismatch)
    distances = np.linalg.norm(predicted[..., :3, 3] - a_from_cubes[:, :3, 3], axis=-1)
    return indices, distances, angles


@dataclass(frozen=True, slots=True, eq=False)
class SymmetryConsensus:
    """The relative pose that most shared positions agree on.

    ``a_from_b`` (4, 4) is the winning hypothesis (from one position, not yet refined);
    ``inliers`` (P,) bool; ``symmetries`` (P,) int, as in :func:`score_relative_pose`;
    ``distances_m``, ``angles_rad`` (P,) per position under ``a_from_b``. ``ambiguous`` is True
    when a hypothesis with a rotation more than 45 deg away has as many inliers.
    """

    a_from_b: np.ndarray
    inliers: np.ndarray
    symmetries: np.ndarray
    distances_m: np.ndarray
    angles_rad: np.ndarray
    ambiguous: bool


def consistent_relative_pose(
    a_from_cubes: np.ndarray,
    b_from_cubes: np.ndarray,
    distance_threshold_m: float,
    angle_threshold_rad: float,
    hypothesis_positions: np.ndarray | None = None,
) -> SymmetryConsensus:
    """Find the ``a_from_b`` consistent across shared positions (the RANSAC core).

    ``a_from_cubes``, ``b_from_cubes`` (P, 4, 4): the two cameras' cube poses at P shared
    positions, each in its own labelling. Every hypothesis is one position's candidate for one of
    the 24 symmetries; its inliers are the positions whose best-symmetry candidate agrees within
    ``distance_threshold_m`` (cube centre) and ``angle_threshold_rad``. ``hypothesis_positions``
    (H,) int selects the positions that seed hypotheses (default: all). The winner has the most
    inliers, ties broken by the lower truncated error (MSAC).
    """
    seeds = np.arange(len(a_from_cubes)) if hypothesis_positions is None else np.asarray(hypothesis_positions)
    if len(seeds) == 0:
        raise CalibrationError("consistent_relative_pose needs at least one position")
    hypotheses = a_from_cubes[seeds, None] @ symmetry_transforms() @ _inverse_all(b_from_cubes[seeds])[:, None]
    hypotheses = hypotheses.reshape(-1, 4, 4)
    indices, distances, angles = score_relative_pose(hypotheses, a_from_cubes, b_from_cubes)
    normalised = np.maximum(distances / distance_threshold_m, angles / angle_threshold_rad)
    inliers = normalised <= 1.0
    counts = inliers.sum(axis=1)
    costs = np.minimum(normalised, 1.0).sum(axis=1)
    best = int(np.lexsort((costs, -counts))[0])
    rivals = hypotheses[counts >= counts[best]]
    rival_angles = nearest_rotation_angle(rivals[:, :3, :3], hypotheses[best, :3, :3])
    return SymmetryConsensus(
        a_from_b=hypotheses[best],
        inliers=inliers[best],
        symmetries=indices[best],
        distances_m=distances[best],
        angles_rad=angles[best],
        ambiguous=bool(np.any(rival_angles > AMBIGUITY_ANGLE_RAD)),
    )


def nearest_rotation_angle(rotations: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Angles (N,) in radians between rotations (N, 3, 3) and one reference rotation (3, 3)."""
    traces = np.einsum("nij,ij->n", rotations, reference)
    return np.arccos(np.clip((traces - 1.0) / 2.0, -1.0, 1.0))


def _inverse_all(a_from_b: np.ndarray) -> np.ndarray:
    """Inverses (N, 4, 4) of N rigid transforms."""
    rotations_t = np.swapaxes(a_from_b[:, :3, :3], 1, 2)
    inverses = np.tile(np.eye(4), (len(a_from_b), 1, 1))
    inverses[:, :3, :3] = rotations_t
    inverses[:, :3, 3] = -np.einsum("nij,nj->ni", rotations_t, a_from_b[:, :3, 3])
    return inverses


def resolve_labelling(reference_from_cubes: np.ndarray, anchor: int = 0) -> np.ndarray:
    """Symmetry indices (N,) that bring N cube poses (N, 4, 4) of one position to the anchor's labelling.

    ``reference_from_cubes`` are the cameras' cube poses mapped into one common frame; index k for
    pose i means ``reference_from_cubes[i] @ S_k ~ reference_from_cubes[anchor]`` (the anchor gets 0).
    Robust to pose errors below 45 deg.
    """
    rotations = reference_from_cubes[:, :3, :3]
    indices, _ = nearest_symmetry(np.swapaxes(rotations, 1, 2) @ rotations[anchor])
    return indices


def resolve_against(reference_from_cube: np.ndarray, reference_from_observed: np.ndarray) -> np.ndarray:
    """Symmetry indices (N,) that bring observed cube poses (N, 4, 4), mapped into the reference
    frame, to the labelling of a known ``reference_from_cube`` (4, 4): index k for pose i means
    ``reference_from_observed[i] @ S_k ~ reference_from_cube``."""
    indices, _ = nearest_symmetry(np.swapaxes(reference_from_observed[:, :3, :3], 1, 2) @ reference_from_cube[:3, :3])
    return indices


def mean_pose(poses: np.ndarray) -> np.ndarray:
    """Chordal mean (4, 4) of poses (N, 4, 4) already in one labelling: the rotation nearest the
    sum of the rotations, the mean translation."""
    u, _, vt = np.linalg.svd(poses[:, :3, :3].sum(axis=0))
    mean = np.eye(4)
    mean[:3, :3] = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    mean[:3, 3] = poses[:, :3, 3].mean(axis=0)
    return mean


def model_faces(camera_from_cubes: np.ndarray, edges_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Model face centres (N, 6, 3) in metres and outward normals (N, 6, 3) of N cube poses (N, 4, 4).

    Faces in ``FACE_NORMALS_CUBE`` order (+x, -x, +y, -y, +z, -z) of each pose's labelling;
    ``edges_m`` (N,) or a scalar edge length.
    """
    normals = np.einsum("nij,fj->nfi", camera_from_cubes[:, :3, :3], FACE_NORMALS_CUBE)
    half_edges = np.broadcast_to(np.asarray(edges_m, dtype=np.float64), (len(camera_from_cubes),)) / 2
    return normals * half_edges[:, None, None] + camera_from_cubes[:, None, :3, 3], normals


def visible_face_indices(symmetry_index: int) -> np.ndarray:
    """Where an observation's +x, +y, +z faces land among the six faces (3,) after its symmetry.

    Indices into ``FACE_NORMALS_CUBE`` / ``CubeObservation.face_centres`` order (+x, -x, +y, -y, +z,
    -z) of the common labelling, for an observation resolved with ``symmetry_index``; an
    observation with fewer faces uses the first ``len(faces)``.
    """
    # A face with normal e_i in the observation's labelling has normal S^T e_i in the common one.
    normals_common = cube_rotations()[symmetry_index].T
    return np.argmax(normals_common.T @ FACE_NORMALS_CUBE.T, axis=1)


def resolve_observation_symmetries(
    observations: Sequence[CubeObservation],
    reference_from_camera: Mapping[str, np.ndarray],
    camera_order: Sequence[str],
) -> dict[tuple[str, str], int]:
    """Symmetry index per ``(serial, position)`` putting every observation in one labelling per position.

    Observations of cameras missing from ``reference_from_camera`` (4, 4 transforms) are skipped.
    At each position the anchor is the first camera in ``camera_order`` that saw it (the booth
    reference when it did) among those with the most faces (a one-face pose is only a placeholder
    about its normal), so ``T_reference_from_camera @ camera_from_cube @ S_k`` is the same cube pose
    for all cameras at that position.
    """
    rank = {serial: i for i, serial in enumerate(camera_order)}
    by_position: dict[str, list[CubeObservation]] = {}
    for observation in observations:
        if observation.serial in reference_from_camera and observation.serial in rank:
            by_position.setdefault(observation.position, []).append(observation)
    resolved: dict[tuple[str, str], int] = {}
    for position, group in by_position.items():
        group.sort(key=lambda observation: rank[observation.serial])
        poses = np.array([reference_from_camera[o.serial] @ o.camera_from_cube for o in group])
        anchor = max(range(len(group)), key=lambda i: (len(group[i].faces), -i))
        for observation, index in zip(group, resolve_labelling(poses, anchor), strict=True):
            resolved[(observation.serial, position)] = int(index)
    return resolved

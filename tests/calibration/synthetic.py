"""A seeded synthetic 3x4 booth: known camera and cube poses, CubeObservations as extraction would give.

World frame: x, y horizontal, z up, metres, origin on the floor at the booth's centre. Four pillars
stand at the corners of a 1.8 x 1.5 m rectangle, each with cameras at three heights, all aimed at
the booth's centre. The cube rests on one face (random yaw, random place near the centre). Each
observation labels the three faces it sees +x, +y, +z through a random one of the three cube
rotations that do so, as a real extraction would, so the 24-fold ambiguity is honest; its pose is
fitted to noisy points sampled on those faces.

:func:`make_level_booth` puts most cube positions level with the middle row, which then sees
two side faces (and sometimes one, as if an occluder hid the other): partial observations whose
planes are fitted the same way, whose centre along the two faces' shared edge is the truth plus
``OUTLINE_SIGMA_M`` noise (what the outline gives), and whose one-face poses are only right in the
face's normal.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cache

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.camera_model import Intrinsics, deproject
from calibration.cube_symmetry import cube_rotations
from calibration.observation import CUBE_EDGE_M, FACE_NORMALS_CUBE, CubeObservation, FacePlane
from calibration.transforms import apply_transform, invert_transform, make_transform

PILLAR_HALF_X_M = 0.9  # half of the booth's 1.8 m side
PILLAR_HALF_Y_M = 0.75  # half of the booth's 1.5 m side
ROW_HEIGHTS_M = (1.85, 1.15, 0.45)  # top row first, as booth.toml lists them
AIM_POINT_WORLD = np.array([0.0, 0.0, 1.0])  # where every camera looks: the body's middle
# Pillars in order round the booth so that neighbouring columns are neighbouring pillars.
PILLAR_SIGNS = ((1, 1), (-1, 1), (-1, -1), (1, -1))
# Cube centre heights: a high and a low band; the middle row sees the top face of low cubes and
# the bottom face of high ones, so each row pair shares positions.
CUBE_HEIGHTS_M = (1.5, 1.42, 1.35, 0.9, 0.82, 0.75)
CUBE_OFFSET_M = 0.25  # cube centres scatter this far around the booth axis
HALF_FOV_RAD = np.radians((43.0, 28.0))  # D435-like depth field of view, horizontal and vertical
DEPTH_RANGE_M = (0.3, 3.0)
MIN_FACE_COS = 0.12  # faces seen at more grazing angles than ~83 deg give extraction too few points
FACE_INSET_M = 0.01  # extraction drops border pixels, so sampled points keep off the edges
POINTS_PER_FACE = 300
NOISE_M = 0.001  # 1 mm depth noise
# The booth's enclosure: walls this far outside the pillars, floor at z = 0, ceiling above.
ROOM_HALF_M = np.array([PILLAR_HALF_X_M + 0.12, PILLAR_HALF_Y_M + 0.12])
CEILING_M = 2.4
ROOM_NOISE_AT_1M_M = 0.0015  # D4xx depth noise grows with the square of depth
# Level with the middle row (1.15 m): it sees two side faces; one high and one low height give it three.
LEVEL_HEIGHTS_M = (1.15, 1.12, 1.18, 1.14, 1.16, 0.82, 1.13, 1.17, 1.50)
OUTLINE_SIGMA_M = 0.001  # the outline's error along a two-face view's edge (the virtual booth measured 0.5 mm)
ONE_FACE_SHARE = 0.15  # of two-face views, this share lose one face to an occluder


def serial_for(row: int, col: int) -> str:
    """Serial number of the camera at 1-based ``row``, ``col``, in the DESIGN.md pattern."""
    return f"21362207{row:02d}{col:02d}"


def look_at(position_world: np.ndarray, target_world: np.ndarray) -> np.ndarray:
    """``world_from_camera`` (4, 4) for a camera (x right, y down, z forward) looking at a target."""
    forward = target_world - position_world
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return make_transform(np.column_stack([right, down, forward]), position_world)


@dataclass(frozen=True, slots=True, eq=False)
class SyntheticBooth:
    """Everything a test needs: the layout, the truth and the observations."""

    rows: tuple[tuple[str, ...], ...]
    reference: str
    world_from_camera: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]  # T_reference_from_camera per serial
    world_from_cube: dict[str, np.ndarray]  # per position, true cube pose (true labelling)
    observations: tuple[CubeObservation, ...]

    def without(self, predicate: Callable[[CubeObservation], bool]) -> SyntheticBooth:
        """A copy without the observations for which ``predicate(observation)`` is true."""
        return replace(self, observations=tuple(o for o in self.observations if not predicate(o)))

    def row_of(self, serial: str) -> int:
        """1-based row of a camera."""
        return next(i for i, row in enumerate(self.rows, start=1) if serial in row)


def booth_cameras() -> tuple[tuple[tuple[str, ...], ...], dict[str, np.ndarray]]:
    """Rows of serials and ``world_from_camera`` for the 12 cameras."""
    rows = []
    world_from_camera = {}
    for row, height in enumerate(ROW_HEIGHTS_M, start=1):
        serials = []
        for col, (sx, sy) in enumerate(PILLAR_SIGNS, start=1):
            serial = serial_for(row, col)
            position = np.array([sx * PILLAR_HALF_X_M, sy * PILLAR_HALF_Y_M, height])
            world_from_camera[serial] = look_at(position, AIM_POINT_WORLD)
            serials.append(serial)
        rows.append(tuple(serials))
    return tuple(rows), world_from_camera


def cube_poses(rng: np.random.Generator, count: int, centred: bool = False) -> dict[str, np.ndarray]:
    """``world_from_cube`` per position name: heights cycle through the bands, random place and yaw."""
    poses = {}
    for k in range(count):
        height = CUBE_HEIGHTS_M[k % len(CUBE_HEIGHTS_M)]
        offset = np.zeros(2) if centred else rng.uniform(-CUBE_OFFSET_M, CUBE_OFFSET_M, 2)
        yaw = rng.uniform(0, 2 * np.pi)
        rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        poses[f"p{k:02d}"] = make_transform(rotation, [offset[0], offset[1], height])
    return poses


def visible_faces(camera_from_cube: np.ndarray, edge_m: float = CUBE_EDGE_M, min_faces: int = 3) -> np.ndarray | None:
    """Indices (at least ``min_faces``) of the faces a camera sees well, or None if it cannot use
    this position."""
    centre = camera_from_cube[:3, 3]
    if not DEPTH_RANGE_M[0] < centre[2] < DEPTH_RANGE_M[1]:
        return None
    if np.any(np.abs(np.arctan2(centre[:2], centre[2])) > HALF_FOV_RAD):
        return None
    face_centres = apply_transform(camera_from_cube, FACE_NORMALS_CUBE * edge_m / 2)
    normals = FACE_NORMALS_CUBE @ camera_from_cube[:3, :3].T
    to_camera = -face_centres / np.linalg.norm(face_centres, axis=1, keepdims=True)
    cosines = np.einsum("ij,ij->i", normals, to_camera)
    faces = np.flatnonzero(cosines > MIN_FACE_COS)
    return faces if len(faces) >= min_faces else None


def labelling_for(faces: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random cube rotation S (3, 3) whose first columns are the visible faces' normals (cube
    frame), in any order: the labelled cube's +x, +y, +z faces, the first ``len(faces)``."""
    visible = FACE_NORMALS_CUBE[faces]
    count = len(faces)
    options = [
        s for s in cube_rotations() if all(np.any(np.all(np.isclose(s.T[:count], n), axis=1)) for n in visible)
    ]
    return options[rng.integers(len(options))]


def fit_face(points_camera: np.ndarray) -> FacePlane:
    """Plane fit (PCA) with the normal pointing towards the camera."""
    centroid = points_camera.mean(axis=0)
    _, _, vt = np.linalg.svd(points_camera - centroid, full_matrices=False)
    normal = vt[2] if vt[2] @ centroid < 0 else -vt[2]
    rms = float(np.sqrt(np.mean(((points_camera - centroid) @ normal) ** 2)))
    return FacePlane(normal=normal, centroid=centroid, points=points_camera, rms_m=rms)


def fit_cube(planes: Sequence[FacePlane], edge_m: float) -> np.ndarray:
    """``camera_from_cube`` (4, 4) from the +x, +y, +z face planes, as the paper's cube model does.

    The rotation is the orthogonal matrix nearest to the three normals (forcing 90 deg); the centre
    lies ``edge_m / 2`` behind each plane. Centroids only fix the plane offsets, because a face's
    sampled points need not be centred on the face.
    """
    normals = np.array([plane.normal for plane in planes])
    u, _, vt = np.linalg.svd(normals.T)
    rotation = u @ vt
    offsets = np.einsum("ij,ij->i", normals, [plane.centroid for plane in planes]) - edge_m / 2
    centre = np.linalg.solve(normals, offsets)
    return make_transform(rotation, centre)


def observe(
    serial: str,
    position: str,
    camera_from_cube_true: np.ndarray,
    rng: np.random.Generator,
    noise_m: float = NOISE_M,
    edge_m: float = CUBE_EDGE_M,
) -> CubeObservation | None:
    """One camera's CubeObservation of the cube at ``camera_from_cube_true``, or None if not seen."""
    faces = visible_faces(camera_from_cube_true, edge_m)
    if faces is None:
        return None
    labelling = labelling_for(faces, rng)
    camera_from_cube = camera_from_cube_true @ make_transform(labelling, np.zeros(3))
    half = edge_m / 2 - FACE_INSET_M
    planes = []
    for axis in range(3):
        # Face +axis of the labelled cube: points on its square, in the labelled cube frame.
        square = rng.uniform(-half, half, (POINTS_PER_FACE, 2))
        points_cube = np.insert(square, axis, edge_m / 2, axis=1)
        points_camera = apply_transform(camera_from_cube, points_cube) + rng.normal(0, noise_m, points_cube.shape)
        planes.append(fit_face(points_camera))
    fitted = fit_cube(planes, edge_m)
    rms = float(np.sqrt(np.mean([p.rms_m**2 for p in planes])))
    return CubeObservation(serial, position, fitted, (planes[0], planes[1], planes[2]), edge_m, rms, 1.0)


def observe_partial(
    serial: str,
    position: str,
    camera_from_cube_true: np.ndarray,
    faces: np.ndarray,
    rng: np.random.Generator,
    noise_m: float = NOISE_M,
    edge_m: float = CUBE_EDGE_M,
) -> CubeObservation:
    """A one- or two-face CubeObservation of the cube at ``camera_from_cube_true`` seeing ``faces``.

    Planes as in :func:`observe`; two faces: the rotation nearest ``[n_x, n_y, n_x x n_y]``, the
    centre from the two planes across their edge and truth + ``OUTLINE_SIGMA_M`` noise along it;
    one face: the normal and its plane's offset, the rest the truth turned up to 20 deg about the
    normal and moved 10 mm in its plane (a placeholder).
    """
    labelling = labelling_for(faces, rng)
    camera_from_cube = camera_from_cube_true @ make_transform(labelling, np.zeros(3))
    half = edge_m / 2 - FACE_INSET_M
    planes = []
    for axis in range(len(faces)):
        square = rng.uniform(-half, half, (POINTS_PER_FACE, 2))
        points_cube = np.insert(square, axis, edge_m / 2, axis=1)
        points_camera = apply_transform(camera_from_cube, points_cube) + rng.normal(0, noise_m, points_cube.shape)
        planes.append(fit_face(points_camera))
    normals = [plane.normal for plane in planes]
    true_rotation, true_centre = camera_from_cube[:3, :3], camera_from_cube[:3, 3]
    if len(faces) == 2:
        u, _, vt = np.linalg.svd(np.column_stack([*normals, np.cross(*normals)]))
        rotation = u @ vt
        edge = rotation[:, 2]
        rows = np.array([*normals, edge])
        offsets = [n @ plane.centroid - edge_m / 2 for n, plane in zip(normals, planes, strict=True)]
        offsets.append(edge @ true_centre + rng.normal(0.0, OUTLINE_SIGMA_M))
        centre, sigma = np.linalg.solve(rows, offsets), OUTLINE_SIGMA_M
    else:
        turn = Rotation.from_rotvec(normals[0] * np.radians(rng.uniform(-20, 20))).as_matrix()
        first = turn @ true_rotation
        u, _, vt = np.linalg.svd(np.column_stack([normals[0], first[:, 1], first[:, 2]]))
        rotation = u @ vt
        in_plane = rng.normal(0.0, 0.01, 3)
        in_plane -= (in_plane @ normals[0]) * normals[0]
        centre = true_centre + in_plane
        centre += (normals[0] @ planes[0].centroid - edge_m / 2 - normals[0] @ centre) * normals[0]
        sigma = float("inf")
    rms = float(np.sqrt(np.mean([p.rms_m**2 for p in planes])))
    return CubeObservation(
        serial, position, make_transform(rotation, centre), tuple(planes), edge_m, rms, 1.0, edge_centre_sigma_m=sigma
    )


@cache
def make_level_booth(seed: int = 0, positions: int = 18, noise_m: float = NOISE_M) -> SyntheticBooth:
    """The booth with the cube mostly level with the middle row (``LEVEL_HEIGHTS_M``): cameras
    that see two faces (or one) give partial observations (:func:`observe_partial`)."""
    rng = np.random.default_rng(seed)
    rows, world_from_camera = booth_cameras()
    reference = rows[0][0]
    reference_from_world = invert_transform(world_from_camera[reference])
    truth = {serial: reference_from_world @ pose for serial, pose in world_from_camera.items()}
    cubes = {}
    for k in range(positions):
        yaw = rng.uniform(0, 2 * np.pi)
        rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        offset = rng.uniform(-CUBE_OFFSET_M, CUBE_OFFSET_M, 2)
        cubes[f"p{k:02d}"] = make_transform(rotation, [*offset, LEVEL_HEIGHTS_M[k % len(LEVEL_HEIGHTS_M)]])
    observations = []
    for position, world_from_cube in cubes.items():
        for serial, world_from_cam in world_from_camera.items():
            camera_from_cube = invert_transform(world_from_cam) @ world_from_cube
            faces = visible_faces(camera_from_cube, min_faces=2)
            if faces is None:
                continue
            if len(faces) == 3:
                observation = observe(serial, position, camera_from_cube, rng, noise_m)
            else:
                if rng.uniform() < ONE_FACE_SHARE:
                    faces = faces[rng.integers(2) :][:1]
                observation = observe_partial(serial, position, camera_from_cube, faces, rng, noise_m)
            if observation is not None:
                observations.append(observation)
    return SyntheticBooth(rows, reference, world_from_camera, truth, cubes, tuple(observations))


@cache  # booths are immutable values; tests share them instead of rebuilding (~0.2 s each)
def make_booth(seed: int = 0, positions: int = 24, noise_m: float = NOISE_M, centred: bool = False) -> SyntheticBooth:
    """The seeded synthetic booth with ``positions`` cube placements and ``noise_m`` point noise."""
    rng = np.random.default_rng(seed)
    rows, world_from_camera = booth_cameras()
    reference = rows[0][0]
    reference_from_world = invert_transform(world_from_camera[reference])
    truth = {serial: reference_from_world @ pose for serial, pose in world_from_camera.items()}
    cubes = cube_poses(rng, positions, centred)
    observations = []
    for position, world_from_cube in cubes.items():
        for serial, world_from_cam in world_from_camera.items():
            observation = observe(serial, position, invert_transform(world_from_cam) @ world_from_cube, rng, noise_m)
            if observation is not None:
                observations.append(observation)
    return SyntheticBooth(rows, reference, world_from_camera, truth, cubes, tuple(observations))


def perturb(observation: CubeObservation, camera_from_camera: np.ndarray) -> CubeObservation:
    """The observation as if everything it saw had moved by ``camera_from_camera`` (4, 4)."""
    faces = tuple(
        FacePlane(
            normal=camera_from_camera[:3, :3] @ face.normal,
            centroid=apply_transform(camera_from_camera, face.centroid[None])[0],
            points=apply_transform(camera_from_camera, face.points),
            rms_m=face.rms_m,
        )
        for face in observation.faces
    )
    return replace(observation, camera_from_cube=camera_from_camera @ observation.camera_from_cube, faces=faces)


def perturb_cube(
    observation: CubeObservation, angle_deg: float, shift_m: float, rng: np.random.Generator
) -> CubeObservation:
    """The observation with its cube (pose and points) turned ``angle_deg`` about its centre, moved ``shift_m``."""
    axis = rng.normal(size=3)
    rotation = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    direction = rng.normal(size=3)
    centre = observation.camera_from_cube[:3, 3]
    shift = shift_m * direction / np.linalg.norm(direction)
    return perturb(observation, make_transform(rotation, centre - rotation @ centre + shift))


def visibility_table(booth: SyntheticBooth) -> dict[str, Sequence[str]]:
    """Positions seen per serial (for debugging a layout)."""
    table: dict[str, list[str]] = {serial: [] for row in booth.rows for serial in row}
    for observation in booth.observations:
        table[observation.serial].append(observation.position)
    return table


def room_planes_world() -> tuple[np.ndarray, np.ndarray]:
    """The enclosure's planes: inward unit normals (6, 3) and offsets (6,) (``n . p = d``), world
    frame, metres: floor, ceiling, walls at -x, +x, -y, +y."""
    normals = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=np.float64)
    offsets = np.array([0.0, -CEILING_M, -ROOM_HALF_M[0], -ROOM_HALF_M[0], -ROOM_HALF_M[1], -ROOM_HALF_M[1]])
    return normals, offsets


def room_depth(
    world_from_camera: np.ndarray,
    intrinsics: Intrinsics,
    rng: np.random.Generator,
    factor: Callable[[np.ndarray], np.ndarray] | None = None,
    stride: int = 4,
    noise_at_1m_m: float = ROOM_NOISE_AT_1M_M,
) -> np.ndarray:
    """Depth image (H, W) metres of the empty enclosure seen from ``world_from_camera``, on every
    ``stride``-th row and column (0, no data, elsewhere: plane finding samples a few thousand pixels
    anyway), with noise growing with depth squared; ``factor`` maps pixels (N, 2) to recorded / true
    depth (N,)."""
    rows, columns = np.mgrid[0 : intrinsics.height : stride, 0 : intrinsics.width : stride]
    pixels = np.column_stack([columns.ravel(), rows.ravel()]).astype(np.float64)
    rays = deproject(intrinsics, pixels, np.ones(len(pixels))) @ world_from_camera[:3, :3].T
    normals, offsets = room_planes_world()
    along = rays @ normals.T
    with np.errstate(divide="ignore"):
        t = (offsets - normals @ world_from_camera[:3, 3])[None, :] / along
    depth = np.where(along < 0, t, np.inf).min(axis=1)  # leaving the room through the nearest plane
    depth = depth * (1.0 if factor is None else factor(pixels))
    depth = depth + rng.normal(0, 1, len(depth)) * noise_at_1m_m * depth**2
    image = np.zeros((intrinsics.height, intrinsics.width))
    image[rows.ravel(), columns.ravel()] = depth
    return image

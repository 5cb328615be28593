"""What feature extraction produces per camera and position, and what graph calibration consumes.

Cube frame: origin at the cube's centre, axes along its face normals, metres. A uniform cube has
24 rotational symmetries, so one camera's ``camera_from_cube`` is known only up to one of them;
resolving which is the calibration's job (see ``calibration.cube_symmetry``).

A camera sees three faces of the cube when it looks at a corner, but only two when it is level
with the cube (a middle row), and one when something hides the rest: an observation holds the
faces it saw, 1 to 3. Three orthogonal planes fix the whole pose. Two fix the rotation and the
centre across the edge they share, not along it: that component comes from the faces' outline
(each face is an ``edge_m`` square, so its points span the edge symmetrically about the centre)
and carries ``edge_centre_sigma_m``. One plane fixes its normal and the centre's distance along
it; the rest of a one-face pose is a rough placeholder from the outline that nothing measures
with. See ``calibration.cube_fit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from calibration.transforms import apply_transform

if TYPE_CHECKING:  # only for the annotation: scene_planes imports Open3D, which this module's users need not
    from calibration.scene_planes import ScenePlane

CUBE_EDGE_M = 0.25  # the paper's green calibration cube

# Corner signs of a unit cube; corner k sits at CORNER_SIGNS[k] * edge / 2 in the cube frame.
CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
# Outward normals of the six faces in the cube frame: +x, -x, +y, -y, +z, -z.
FACE_NORMALS_CUBE = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
MAX_VISIBLE_FACES = 3  # a camera in front of a convex cube sees at most three of its faces


@dataclass(frozen=True, slots=True, eq=False)
class FacePlane:
    """One visible face as fitted in the camera frame.

    ``normal`` (3,) unit vector pointing out of the cube (towards the camera); ``centroid`` (3,)
    metres, mean of the face's points; ``points`` (N, 3) metres, the points assigned to the face;
    ``rms_m`` their RMS distance to the fitted plane.
    """

    normal: np.ndarray
    centroid: np.ndarray
    points: np.ndarray
    rms_m: float


@dataclass(frozen=True, slots=True, eq=False)
class CubeObservation:
    """The cube as one camera saw it at one position.

    ``camera_from_cube`` (4, 4) places the cube frame in the camera frame; ``faces`` are the
    visible faces, 1 to 3 of them: the cube frame's +x, +y and +z faces, in that order, the first
    ``len(faces)`` (so with two faces their shared edge runs along the cube's z axis). ``edge_m`` is
    the edge length used for the model (the known edge unless it was fitted); ``rms_m`` is the
    RMS point-to-model distance in metres; ``quality`` in [0, 1] (1 = perfect). ``scene_planes``:
    the large planes (floor, walls) the camera saw outside the cube in the same frames, largest
    first (see ``calibration.scene_planes``; empty if none were extracted).
    ``edge_centre_sigma_m``: with two faces, the 1-sigma in metres of the centre's component along
    their shared edge, which only the faces' outline fixes (inf when the outline was cut off, by
    an occluder or the image border); 0 with three faces; inf with one (see the module docstring).
    """

    serial: str
    position: str
    camera_from_cube: np.ndarray
    faces: tuple[FacePlane, ...]
    edge_m: float
    rms_m: float
    quality: float
    scene_planes: tuple[ScenePlane, ...] = ()
    edge_centre_sigma_m: float = 0.0

    @property
    def complete(self) -> bool:
        """True when all three faces a camera can see were seen: the pose is fixed by planes alone."""
        return len(self.faces) == MAX_VISIBLE_FACES

    @property
    def pose_known(self) -> bool:
        """True when ``camera_from_cube`` is measured in all six degrees of freedom: three faces,
        or two with an uncut outline along their shared edge."""
        return self.complete or (len(self.faces) == MAX_VISIBLE_FACES - 1 and math.isfinite(self.edge_centre_sigma_m))

    @property
    def face_centres(self) -> np.ndarray:
        """Model centres (6, 3) of all six faces in the camera frame, metres, +x, -x, +y, -y, +z, -z."""
        return apply_transform(self.camera_from_cube, FACE_NORMALS_CUBE * self.edge_m / 2)

    @property
    def face_normals(self) -> np.ndarray:
        """Model outward normals (6, 3) of all six faces in the camera frame."""
        return FACE_NORMALS_CUBE @ self.camera_from_cube[:3, :3].T

    @property
    def corners(self) -> np.ndarray:
        """Model corners (8, 3) in the camera frame, metres."""
        return apply_transform(self.camera_from_cube, CORNER_SIGNS * self.edge_m / 2)

    @property
    def points(self) -> np.ndarray:
        """All face points (N, 3) in the camera frame, metres."""
        return np.concatenate([face.points for face in self.faces])


@dataclass(frozen=True, slots=True)
class RejectedObservation:
    """An observation that did not yield a cube, with a reason a user can act on."""

    serial: str
    position: str
    reason: str

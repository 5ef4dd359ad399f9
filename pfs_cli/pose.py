"""The pose convention of pfs: written here once, used everywhere.

Convention id: ``pfs-v1``.

Frames
------
* **Object frame** ``norm`` (mesh.py's names, docs/ARCHITECTURE.md, "Frames"): the user's
  mesh after the up-axis alignment done by :mod:`pfs_cli.mesh` (``--up``; the ``canon``
  frame): right-handed, **+Z up**, then centred on the bounding-box centre (``norm``).
  ``canon`` and ``norm`` share their axes, so a rotation built here is ``R_norm2cam``
  (= ``R_canon2cam``); records report ``R_obj2cam`` in the mesh FILE's frame (``orig``):
  ``R_orig2cam = R_norm2cam @ R_orig2canon``. The "front" of an
  object is the side facing **-Y** (a Y-up OBJ/glTF file whose front faces +Z
  lands there after ``--up y``).
* **Camera frame** ``cam``: OpenCV, x right, y down, z forward (along the
  optical axis, into the scene). OpenGL frames exist only inside
  :mod:`pfs_cli.render`, through :func:`pfs_cli.camera.opencv_to_opengl`.
* ``R_norm2cam`` (3x3) maps object coordinates to camera coordinates:
  ``p_cam = R_norm2cam @ p_norm + t_norm2cam``. Column vectors, degrees in all
  public names (``*_deg``), radians only inside functions.

Viewpoint (azimuth, elevation, in-plane), degrees
-------------------------------------------------
A camera looks at the object's origin from the direction

    C(a, e) = (sin a * cos e,  -cos a * cos e,  sin e)        (in ``norm``)

* **azimuth** ``a`` in [0, 360): the camera's angle about +Z (up). ``a = 0``:
  the camera is in front of the object (on -Y) and sees its front; ``a = 90``:
  the camera is on +X (it has walked counter-clockwise around the object, seen
  from above) and sees the object's +X side.
* **elevation** ``e`` in [-90, 90]: the camera's angle above the horizontal
  plane. ``e = 90``: looking straight down at the top.
* **in-plane** ``i`` in [-180, 180): rotation about the optical axis.
  ``i = 0``: the object's up axis projects to "up" in the image (for
  |e| < 90). Positive ``i`` turns the object's image **counter-clockwise**
  as a person sees the picture.

The camera axes at ``i = 0`` are (in ``norm``): forward ``f = -C``, right
``r = (cos a, sin a, 0)``, down ``d = f x r``. Then

    R_norm2cam = Rz(-i) @ [r; d; f]      (rows r, d, f)

where ``Rz(t)`` is the rotation by ``t`` about the camera z axis. Worked
example: ``Viewpoint(0, 0, 0)`` gives ``R_norm2cam = [[1,0,0],[0,0,-1],[0,1,0]]``:
object +X goes to image right, object +Z (up) to image up (-y_cam), object +Y
(the back) away from the camera. See docs/CONVENTIONS.md for a picture.

At |e| = 90 azimuth and in-plane are not separable; :func:`rotation_to_viewpoint`
then returns azimuth 0 and puts everything in the in-plane angle.

Rotation builders
-----------------
Every rotation matrix of pfs is built here, by a ``<source>_to_rotation`` function
(3x3 float64, proper, acting on column vectors: ``p' = R @ p``; angles in degrees;
right-handed: a positive angle turns counter-clockwise seen from the tip of the axis):
:func:`viewpoint_to_rotation`, :func:`angle_to_rotation_x` / ``_y`` / ``_z``,
:func:`axis_angle_to_rotation`, :func:`vectors_to_rotation`,
:func:`quaternion_to_rotation` and :func:`random_rotation`.

Bins (the network's heads)
--------------------------
15 deg bins: azimuth 24 bins over [0, 360), elevation 12 bins over [-90, 90],
in-plane 24 bins over [-180, 180). Each angle is a bin index plus an offset in
[-1, 1] of half a bin around the bin centre:

    angle = low + (bin + 0.5 + offset / 2) * 15
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONVENTION_ID = "pfs-v1"
BIN_SIZE_DEG = 15.0

# name -> (low_deg, span_deg, periodic)
ANGLE_RANGES: dict[str, tuple[float, float, bool]] = {
    "azimuth": (0.0, 360.0, True),
    "elevation": (-90.0, 180.0, False),
    "inplane": (-180.0, 360.0, True),
}
ANGLE_NAMES = ("azimuth", "elevation", "inplane")


def n_bins(angle: str, bin_size_deg: float = BIN_SIZE_DEG) -> int:
    """Number of bins of one angle (24 / 12 / 24 at 15 deg)."""
    return int(round(ANGLE_RANGES[angle][1] / bin_size_deg))


def wrap_deg(angle_deg, low_deg: float = 0.0):
    """Wrap angles (scalar or array) into [low, low + 360)."""
    return (np.asarray(angle_deg, dtype=np.float64) - low_deg) % 360.0 + low_deg


@dataclass(frozen=True)
class Viewpoint:
    """A viewpoint in degrees, normalised on construction.

    azimuth_deg in [0, 360), elevation_deg in [-90, 90], inplane_deg in [-180, 180).
    """

    azimuth_deg: float
    elevation_deg: float
    inplane_deg: float = 0.0

    def __post_init__(self):
        vals = (self.azimuth_deg, self.elevation_deg, self.inplane_deg)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f"viewpoint angles must be finite, got {vals}")
        if not -90.0 - 1e-6 <= float(self.elevation_deg) <= 90.0 + 1e-6:
            raise ValueError(f"elevation must be in [-90, 90] deg, got {self.elevation_deg}")
        object.__setattr__(self, "azimuth_deg", float(wrap_deg(self.azimuth_deg, 0.0)) % 360.0)
        object.__setattr__(self, "elevation_deg", float(np.clip(self.elevation_deg, -90.0, 90.0)))
        inp = float(wrap_deg(self.inplane_deg, -180.0))
        object.__setattr__(self, "inplane_deg", -180.0 if inp >= 180.0 else inp)

    def as_dict(self) -> dict[str, float]:
        return {"azimuth": self.azimuth_deg, "elevation": self.elevation_deg, "inplane": self.inplane_deg}

    @classmethod
    def from_dict(cls, d: dict) -> "Viewpoint":
        return cls(float(d["azimuth"]), float(d["elevation"]), float(d.get("inplane", 0.0)))


def camera_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the object origin to the camera, in ``norm`` (C(a, e) above)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), math.sin(e)])


# --- rotation builders (conventions: module doc, "Rotation builders") ----------------------------


def angle_to_rotation_x(angle_deg: float) -> np.ndarray:
    """3x3 rotation by ``angle_deg`` (degrees) about +X, turning +Y towards +Z:
    ``[[1, 0, 0], [0, c, -s], [0, s, c]]``."""
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def angle_to_rotation_y(angle_deg: float) -> np.ndarray:
    """3x3 rotation by ``angle_deg`` (degrees) about +Y, turning +Z towards +X:
    ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``."""
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def angle_to_rotation_z(angle_deg: float) -> np.ndarray:
    """3x3 rotation by ``angle_deg`` (degrees) about +Z, turning +X towards +Y:
    ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``. In ``norm`` (+Z up): counter-clockwise seen from above."""
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rodrigues(k: np.ndarray, sin: float, cos: float) -> np.ndarray:
    """Rodrigues' formula: the rotation about the unit axis ``k`` (3,) by the angle of ``sin`` and ``cos``."""
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * K + (1 - cos) * (K @ K)


def axis_angle_to_rotation(axis, angle_deg: float) -> np.ndarray:
    """3x3 rotation by ``angle_deg`` (degrees, right-handed) about ``axis`` ((3,), any length but zero).

    Raises ValueError for a zero or non-finite axis.
    """
    n = float(np.linalg.norm(axis))
    if not (math.isfinite(n) and n > 0.0):
        raise ValueError(f"rotation axis must be non-zero and finite, got {axis!r}")
    k = np.asarray(axis, float) / n
    t = math.radians(angle_deg)
    return _rodrigues(k, math.sin(t), math.cos(t))


def vectors_to_rotation(v_from, v_to) -> np.ndarray:
    """The smallest 3x3 rotation taking the direction of ``v_from`` (3,) onto that of ``v_to`` (3,)
    (lengths do not matter, neither may be zero): about ``v_from x v_to``, by the angle between them.
    Opposite directions: a half turn about an axis perpendicular to ``v_from``."""
    a = np.asarray(v_from, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = np.asarray(v_to, dtype=np.float64)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        return _rodrigues(perp / np.linalg.norm(perp), 0.0, -1.0)
    return _rodrigues(axis / s, s, c)


def quaternion_to_rotation(q_wxyz) -> np.ndarray:
    """3x3 rotation of a quaternion ``(w, x, y, z)`` ((4,), scalar first: roma and scipy put it last),
    normalised here (any length but zero)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A 3x3 rotation uniformly distributed on SO(3) (of a random unit quaternion)."""
    return quaternion_to_rotation(rng.normal(size=4))


def viewpoint_to_rotation(vp: Viewpoint) -> np.ndarray:
    """Viewpoint -> ``R_norm2cam`` (3x3, OpenCV camera). The one angles->matrix function."""
    a = math.radians(vp.azimuth_deg)
    f = -camera_direction(vp.azimuth_deg, vp.elevation_deg)
    r = np.array([math.cos(a), math.sin(a), 0.0])
    d = np.cross(f, r)
    R_view = np.stack([r, d, f])
    return angle_to_rotation_z(-vp.inplane_deg) @ R_view


def rotation_to_viewpoint(R_norm2cam: np.ndarray) -> Viewpoint:
    """``R_norm2cam`` -> Viewpoint (inverse of :func:`viewpoint_to_rotation`)."""
    R = project_to_so3(np.asarray(R_norm2cam, dtype=np.float64))
    f = R[2]  # optical axis in norm
    e = math.degrees(math.asin(float(np.clip(-f[2], -1.0, 1.0))))
    if math.hypot(f[0], f[1]) < 1e-9:
        a = 0.0
    else:
        a = math.degrees(math.atan2(-f[0], f[1]))
    R_view = viewpoint_to_rotation(Viewpoint(a, e, 0.0))
    Rz = R @ R_view.T  # = angle_to_rotation_z(-i)
    i = -math.degrees(math.atan2(Rz[1, 0], Rz[0, 0]))
    return Viewpoint(a, e, i)


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), for slightly non-orthonormal inputs."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def geodesic_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic distance ||log(R_a^T R_b)||_F / sqrt(2), in degrees, in [0, 180]."""
    M = np.asarray(R_a, dtype=np.float64).T @ np.asarray(R_b, dtype=np.float64)
    cos = (np.trace(M) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


def angle_to_bin(angle: str, value_deg, bin_size_deg: float = BIN_SIZE_DEG):
    """Angle(s) in degrees -> (bin index, offset in [-1, 1]). Vectorised."""
    low, span, periodic = ANGLE_RANGES[angle]
    nb = n_bins(angle, bin_size_deg)
    v = np.asarray(value_deg, dtype=np.float64)
    rel = (v - low) % span if periodic else np.clip(v - low, 0.0, span)
    b = np.minimum(np.floor(rel / bin_size_deg).astype(np.int64), nb - 1)
    offset = (rel / bin_size_deg - b - 0.5) * 2.0
    return b, np.clip(offset, -1.0, 1.0)


def bin_to_angle(angle: str, bin_index, offset=0.0, bin_size_deg: float = BIN_SIZE_DEG):
    """(bin index, offset in [-1, 1]) -> angle in degrees, in the angle's range."""
    low, span, periodic = ANGLE_RANGES[angle]
    rel = (np.asarray(bin_index, dtype=np.float64) + 0.5 + np.asarray(offset, dtype=np.float64) / 2.0) * bin_size_deg
    rel = rel % span if periodic else np.clip(rel, 0.0, span)
    return rel + low

"""Rotational symmetries of a mesh, found from its surface (issue 30).

The result has the form of BOP's ``models_info.json``: ``symmetries_continuous`` (a list of
``{"axis": [x, y, z], "offset": [x, y, z]}``: rotation by any angle about the axis through
``offset``) and ``symmetries_discrete`` (a list of 4x4 transforms, row-major, 16 numbers), both in
the mesh FILE's frame (``orig``) and units, like BOP. As in BOP (bop_toolkit's
``get_symmetry_transformations``), the group is every discrete member combined with every rotation
about the continuous axes; the discrete list holds the members other than the identity, and with a
continuous axis only what the axis does not already give (a cylinder: the axis and one half-turn
flip about a perpendicular axis).

Method (:func:`detect_symmetries`):

1. The surface's area-weighted centroid and covariance, in closed form over the triangles. Every
   rotational symmetry of the surface fixes the centroid and maps the principal axes onto principal
   axes: a 2-fold axis is an eigenvector, an n-fold axis (n >= 3) or a continuous axis is the unique
   eigenvector of a repeated eigenvalue, and three equal eigenvalues (a cube, a sphere) leave the
   axes to be found among the dominant face-normal directions and the directions of the farthest
   points.
2. Each candidate is tested by surface distance: points sampled on the surface (fixed seed) are
   rotated and their nearest-neighbour distances to a denser sample of the same surface (a KD-tree)
   compared with the distances of an independent, unrotated sample (the sampling noise), in both
   directions (R and R^-1). A rotation is a symmetry when the mean distance grows by at most
   ``tolerance`` x the diameter and the tail (the mean of the farthest 1%) by at most
   ``tail_tolerance`` x the diameter, so that a small notch breaks it; and the tail may not be
   concentrated: a tail growth above 0.8% of the diameter and more than 9 times the mean growth is a
   small part that the rotation does not map onto itself (a bowl's toppings, a plug's pins, a column's
   capital), where an evenly spread growth (tessellation, an eggbox's cells) is tolerated.
3. About a candidate axis: several unrelated angles (continuous; when they nearly hold, also about the
   line re-fitted within 3 degrees and 3% of the diameter of it, whose point becomes the offset: a label
   on one side of a bottle moves the centroid off the axis), else the largest n-fold in
   2..12; half-turn flips about perpendicular axes are searched by a scan of the angle in the plane
   (refined), when the plane's two eigenvalues are equal.
4. The found rotations are closed into a group (at most 60 members: the icosahedron's) one generator at a
   time, highest order and best fit first: a generator about an axis within 5 degrees of a kept one's (the
   same axis found twice, e.g. an eigenvector of a repeated eigenvalue and the refined flip near it) is
   dropped, and so is one whose group overflows or has a member that fails the test; the result is always
   a closed group, written in the minimal form above.

Work is done in the mesh's ``norm`` frame (unit bounding sphere), so the tolerances do not depend
on the file's units; the result is converted back to ``orig``. A fixed number of points is sampled
whatever the face count: a 100k-face mesh takes a fraction of a second (tests/test_symmetry.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULT_TOLERANCE = 0.006  # mean-distance growth, share of the diameter
DEFAULT_TAIL_TOLERANCE = 0.033  # growth of the mean of the farthest 1% of the points, share of the diameter
CONCENTRATION = 9.0  # a tail growth above this many times the mean growth is a local part that breaks the symmetry
CONCENTRATION_FLOOR = 0.008  # ... when the tail grows by more than this share of the diameter
MEAN_FLOOR = 1e-4  # the mean growth counted in that ratio is at least this share of the diameter
N_QUERY = 2500  # points rotated per test
N_REFERENCE = 25000  # points of the KD-tree the rotated points are matched against
MAX_FOLD = 12
MAX_GROUP = 60
MERGE_AXIS_DEG = 5.0  # two generators' axes closer than this are one axis estimated twice (D12's flips: 15 deg apart)
CONTINUOUS_ANGLES_DEG = (23.0, 51.0, 97.0, 137.0, 163.0)  # unrelated to 360/n for n <= 12
EIG_TOL = 0.05  # relative difference of two covariance eigenvalues taken as equal


@dataclass
class Symmetries:
    """The rotational symmetries of a mesh, BOP style, in the mesh file's frame and units."""

    continuous: list[dict] = field(default_factory=list)  # {"axis": [3], "offset": [3]}
    discrete: list[list[float]] = field(default_factory=list)  # 4x4 row-major flattened, identity left out
    info: dict = field(default_factory=dict)  # how it was found (kind, scores, seconds); not part of to_dict

    # --- the BOP form -------------------------------------------------------------------------

    @property
    def is_symmetric(self) -> bool:
        return bool(self.continuous or self.discrete)

    def to_dict(self) -> dict:
        """The BOP ``models_info.json`` fields of one object (plain lists of floats: JSON-safe)."""
        return {
            "symmetries_continuous": [
                {"axis": [float(x) for x in c["axis"]], "offset": [float(x) for x in c["offset"]]}
                for c in self.continuous
            ],
            "symmetries_discrete": [[float(x) for x in d] for d in self.discrete],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Symmetries:
        """Read the fields of :meth:`to_dict`, or one object of a BOP ``models_info.json`` (other
        keys, such as ``diameter``, are ignored; absent fields mean no symmetry of that kind)."""
        if not isinstance(d, dict):
            raise ValueError(f"symmetries: expected an object, got {type(d).__name__}")
        cont = []
        for c in d.get("symmetries_continuous", []) or []:
            axis = np.asarray(c["axis"], dtype=np.float64).reshape(3)
            offset = np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3)
            n = np.linalg.norm(axis)
            if not (np.isfinite(axis).all() and np.isfinite(offset).all() and n > 1e-12):
                raise ValueError(f"symmetries_continuous: bad axis {c.get('axis')!r}")
            cont.append({"axis": (axis / n if abs(n - 1) > 1e-9 else axis).tolist(), "offset": offset.tolist()})
        disc = []
        for m in d.get("symmetries_discrete", []) or []:
            a = np.asarray(m, dtype=np.float64)
            if a.size != 16 or not np.isfinite(a).all():
                raise ValueError("symmetries_discrete: each entry must be 16 finite numbers (a 4x4, row-major)")
            disc.append(a.reshape(16).tolist())
        return cls(cont, disc)

    # --- the group, for evaluation ------------------------------------------------------------

    def transforms(self, step_deg: float = 5.0) -> np.ndarray:
        """The group's members as 4x4 transforms of the file's frame, (K, 4, 4), identity first:
        the identity and the discrete members, each combined with rotations about the continuous
        axes every ``step_deg`` degrees (BOP's discretisation). Several continuous axes (a sphere)
        give a sampling of all rotations."""
        disc = [np.eye(4)] + [np.asarray(d, dtype=np.float64).reshape(4, 4) for d in self.discrete]
        if not self.continuous:
            return np.stack(disc)
        if len(self.continuous) >= 2:  # rotation-invariant about a point: sample SO(3)
            o = np.asarray(self.continuous[0]["offset"], dtype=np.float64)
            out = [np.eye(4)]
            for R in _so3_grid(step_deg):
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = o - R @ o
                out.append(T)
            return np.stack(out)
        c = self.continuous[0]
        axis, o = np.asarray(c["axis"], dtype=np.float64), np.asarray(c["offset"], dtype=np.float64)
        n = max(1, int(math.ceil(360.0 / step_deg)))
        out = []
        for Td in disc:
            for k in range(n):
                R = _axis_angle(axis, 2 * math.pi * k / n)
                Tc = np.eye(4)
                Tc[:3, :3] = R
                Tc[:3, 3] = o - R @ o
                out.append(Tc @ Td)
        return np.stack(out)

    def rotations(self, step_deg: float = 5.0) -> np.ndarray:
        """The rotation parts of :meth:`transforms`, (K, 3, 3), identity first (file's frame)."""
        return self.transforms(step_deg)[:, :3, :3]

    def rotations_norm(self, mesh, step_deg: float = 5.0) -> np.ndarray:
        """The same rotations in the mesh's ``canon`` / ``norm`` axes: ``R_orig2canon R R_orig2canon^T``."""
        Ru = np.asarray(mesh.R_orig2canon, dtype=np.float64)
        return np.einsum("ij,kjl,ml->kim", Ru, self.rotations(step_deg), Ru)

    @property
    def kind(self) -> str:
        """A short name: ``none``, ``C<n>`` (n-fold about one axis), ``D<n>`` (n-fold plus flips),
        ``D2``, ``T12``, ``O24``, ``I60``, ``continuous``, ``continuous+flip``, ``spherical``, or
        ``discrete<k>`` for another set of k members."""
        if self.info.get("kind"):
            return self.info["kind"]
        if len(self.continuous) >= 2:
            return "spherical"
        if self.continuous:
            return "continuous+flip" if self.discrete else "continuous"
        return f"discrete{len(self.discrete) + 1}" if self.discrete else "none"


# --- the "symmetry" object of an embedding's meta / a pose record ------------------------------

SOURCES = ("detected", "file", "dataset")  # where a shape's symmetry came from


def symmetry_meta(sym, source: str) -> dict:
    """The embedding's / record's ``symmetry`` object of a :class:`pfs_cli.symmetry.Symmetries`."""
    return {"source": source, "kind": sym.kind, **sym.to_dict()}


def check_symmetry_meta(d) -> str | None:
    """The problem of a ``symmetry`` object (an embedding's meta), or None when it is valid."""
    if not isinstance(d, dict):
        return f"is {type(d).__name__}, not an object"
    for key in ("source", "kind", "symmetries_continuous", "symmetries_discrete"):
        if key not in d:
            return f"lacks {key}"
    if d["source"] not in SOURCES:
        return f"source {str(d['source'])[:20]!r} is not one of {', '.join(SOURCES)}"
    if not isinstance(d["kind"], str):
        return "kind is not a string"
    if not isinstance(d["symmetries_continuous"], list) or not isinstance(d["symmetries_discrete"], list):
        return "symmetries_continuous / symmetries_discrete are not lists"
    try:
        sym = Symmetries.from_dict(d)
    except (ValueError, KeyError, TypeError) as e:
        return f"is not BOP symmetries ({type(e).__name__}: {str(e)[:80]})"
    for m in sym.discrete:
        R = np.asarray(m, float).reshape(4, 4)[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or abs(np.linalg.det(R) - 1.0) > 1e-3:
            return "symmetries_discrete holds a matrix that is not a proper rotation"
    return None


# --- detection ---------------------------------------------------------------------------------


def detect_symmetries(mesh, tolerance: float = DEFAULT_TOLERANCE, tail_tolerance: float = DEFAULT_TAIL_TOLERANCE,
                      seed: int = 0, n_query: int = N_QUERY, n_reference: int = N_REFERENCE) -> Symmetries:
    """The rotational symmetries of ``mesh`` (a loaded Mesh, or a trimesh.Trimesh whose frame is taken as the
    file's), by the method of the module doc: :func:`pfs_cli.symmetry_detect.detect_symmetries`."""
    from .symmetry_detect import detect_symmetries as detect

    return detect(mesh, tolerance=tolerance, tail_tolerance=tail_tolerance, seed=seed, n_query=n_query,
                  n_reference=n_reference)


def _axis_angle(axis, angle: float) -> np.ndarray:
    """The rotation by ``angle`` radians about ``axis`` (:func:`pfs_cli.pose.axis_angle_to_rotation`)."""
    from .pose import axis_angle_to_rotation

    return axis_angle_to_rotation(axis, math.degrees(angle))


def _so3_grid(step_deg: float) -> list[np.ndarray]:
    """Rotations covering SO(3) about every ``step_deg`` (axis on a Fibonacci sphere x angle)."""
    n_angle = max(2, int(math.ceil(180.0 / step_deg)))
    n_axis = max(4, int(math.ceil(4 * math.pi / math.radians(step_deg) ** 2)))
    axes = fibonacci_sphere(n_axis)
    return [_axis_angle(a, math.pi * k / n_angle) for a in axes for k in range(1, n_angle + 1)]


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (a Fibonacci lattice), [n, 3]."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)



"""Load, validate and normalise meshes.

Frames (see :mod:`pfs_cli.pose`):

* ``orig``: the file's own frame and units.
* ``canon``: ``orig`` rotated so that the chosen up axis (``--up``, default
  ``y``: the OBJ / glTF habit) becomes +Z. Same units and origin as ``orig``.
* ``norm``: ``canon`` moved so that the bounding-box centre is at the origin
  and scaled to a unit bounding sphere (the farthest vertex at distance 1).
  Renders and the network work here; reported poses are converted back.

``p_norm = scale * (R_orig2canon @ p_orig - center_canon)``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import file_sha256
from .errors import PfsError

UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
DEFAULT_UP = "y"
MAX_FACES = 5_000_000  # beyond this we refuse: rendering it on a CPU would take minutes
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
# What renders at predict time and the template bank draw at most this many faces (Mesh.simplified):
# at renders up to ~256 px the silhouette is the original's, and a 1.3M-face mesh costs what a 20k one does.
RENDER_MAX_FACES = 20_000


class MeshError(PfsError):
    """A mesh file that cannot be used; the message names the file, the problem and the fix."""


def up_rotation(up: str) -> np.ndarray:
    """``R_orig2canon``: a proper rotation taking the ``up`` axis to +Z.

    For ``y``: (x, y, z) -> (x, -z, y), Blender's import of a Y-up file, so that
    a front facing +Z ends up facing -Y.
    """
    table = {
        "z": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "-z": [[1, 0, 0], [0, -1, 0], [0, 0, -1]],
        "y": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
        "-y": [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
        "x": [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
        "-x": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
    }
    if up not in table:
        raise MeshError(f"unknown up axis {up!r}: use one of {', '.join(UP_AXES)}")
    return np.array(table[up], dtype=np.float64)


@dataclass
class Mesh:
    """A loaded mesh in the ``norm`` frame, with the transform back to the file's frame."""

    path: str
    trimesh: object  # trimesh.Trimesh in the norm frame (visuals kept)
    up: str
    R_orig2canon: np.ndarray
    center_canon: np.ndarray  # bounding-box centre, canon frame, file units
    scale: float  # file units -> norm units (1 / bounding-sphere radius)
    sha256: str  # of the file bytes
    has_color: bool = False
    extra: dict = field(default_factory=dict)
    # faces of the mesh this one was simplified from (None: not a simplified copy), see simplified()
    simplified_from_faces: int | None = None
    _simplified: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def radius(self) -> float:
        """Bounding-sphere radius in file units."""
        return 1.0 / self.scale

    @property
    def cache_key(self) -> str:
        return f"{self.sha256[:16]}-up{self.up}"

    @property
    def vertices(self) -> np.ndarray:
        return np.asarray(self.trimesh.vertices)

    @property
    def faces(self) -> np.ndarray:
        return np.asarray(self.trimesh.faces)

    def norm_to_orig(self, points_norm: np.ndarray) -> np.ndarray:
        p = np.asarray(points_norm, dtype=np.float64) / self.scale + self.center_canon
        return p @ self.R_orig2canon  # R^T applied to row vectors

    def pose_to_orig(self, R_norm2cam: np.ndarray, t_norm2cam_orig_units: np.ndarray | None = None):
        """A pose of the ``norm`` mesh -> ``(R_orig2cam, t_orig2cam)`` of the file's mesh.

        ``t_norm2cam_orig_units``: where the norm origin (the bbox centre) sits in the camera,
        in the file's units. Returns t None when it is None.
        """
        R = np.asarray(R_norm2cam, dtype=np.float64) @ self.R_orig2canon
        if t_norm2cam_orig_units is None:
            return R, None
        t = np.asarray(t_norm2cam_orig_units, dtype=np.float64) - np.asarray(R_norm2cam) @ self.center_canon
        return R, t

    def pose_to_norm_file_units(self, R_orig2cam: np.ndarray, t_orig2cam: np.ndarray | None = None):
        """Inverse of :meth:`pose_to_orig`: a pose of the file's mesh -> ``(R_norm2cam, t_norm2cam)``
        with t still in the file's units (multiply by :attr:`scale` for norm units; None if not given).

        ``t_norm2cam`` is where the norm origin (the bbox centre) sits in the camera."""
        R_norm = np.asarray(R_orig2cam, dtype=np.float64) @ self.R_orig2canon.T
        if t_orig2cam is None:
            return R_norm, None
        return R_norm, np.asarray(t_orig2cam, dtype=np.float64) + R_norm @ self.center_canon

    pose_from_orig = pose_to_norm_file_units  # deprecated name (it hid the frames): use pose_to_norm_file_units

    def simplified(self, max_faces: int = RENDER_MAX_FACES) -> "Mesh":
        """A copy of at most ``max_faces`` faces for rendering, in the SAME frames (same ``center_canon``,
        ``scale``, ``R_orig2canon``, ``up``, ``sha256``), so every pose of this mesh is a pose of the copy.

        ``self`` when it has ``max_faces`` faces or fewer (small meshes are never touched). Otherwise
        vertex clustering (:func:`cluster_simplify`): the silhouette is kept at renders up to ~256 px,
        thin parts and holes included; the copy is geometry only (grey: no texture or colours).
        Cached on this instance per ``max_faces``; the copy has its own render scenes (a new object)."""
        if len(self.trimesh.faces) <= max_faces:
            return self
        copy = self._simplified.get(max_faces)
        if copy is None:
            import trimesh

            v, f = cluster_simplify(self.vertices, self.faces, max_faces)
            tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
            copy = Mesh(self.path, tm, self.up, self.R_orig2canon, self.center_canon, self.scale, self.sha256,
                        has_color=False, simplified_from_faces=len(self.trimesh.faces))
            self._simplified[max_faces] = copy
        return copy

    @property
    def simplified_copies(self) -> tuple:
        """The simplified copies made so far (:meth:`simplified`), so a renderer can forget their scenes too."""
        return tuple(self._simplified.values())

    def sample_points(self, n: int = 2500, seed: int = 0) -> np.ndarray:
        """``n`` points on the surface, norm frame, (n, 3) float32, reproducible for a seed."""
        import trimesh

        pts, _ = trimesh.sample.sample_surface(self.trimesh, n, seed=seed)
        return np.asarray(pts, dtype=np.float32)


def _normal_buckets(v: np.ndarray, f: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """Per vertex, 0..5: the signed axis its area-weighted normal (``fn``: face normals x 2 area) points
    along most (+x, -x, +y, ...)."""
    vn = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            vn[:, c] += np.bincount(f[:, k], weights=fn[:, c], minlength=len(v))
    axis = np.abs(vn).argmax(axis=1)
    negative = vn[np.arange(len(v)), axis] < 0
    return (2 * axis + negative).astype(np.int64)


def _cluster(v: np.ndarray, f: np.ndarray, bucket: np.ndarray, cell: float):
    """Vertices grouped per (grid cell of side ``cell``, normal bucket); faces whose corners merged and
    repeated faces dropped. Returns ``(cluster of each vertex, kept faces in cluster ids, clusters)``."""
    ijk = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    n = ijk.max(axis=0) + 1
    key = ((ijk[:, 0] * n[1] + ijk[:, 1]) * n[2] + ijk[:, 2]) * 6 + bucket
    _, inverse = np.unique(key, return_inverse=True)
    inverse = inverse.ravel()
    k = int(inverse.max()) + 1
    nf = inverse[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    s = np.sort(nf, axis=1)
    if k < 2**21:  # three ids in one int64
        m = np.int64(k)
        _, first = np.unique((s[:, 0] * m + s[:, 1]) * m + s[:, 2], return_index=True)
    else:
        _, first = np.unique(s, axis=0, return_index=True)
    return inverse, nf[np.sort(first)], k


def _quadric_points(v: np.ndarray, f: np.ndarray, e: np.ndarray, nf: np.ndarray, mean: np.ndarray,
                    cell: float) -> np.ndarray:
    """Each cluster's point nearest (least squares, area-weighted) to the planes of the faces around
    it (Lindstrom's vertex clustering with quadrics): on curved parts it stays on the surface where the
    mean would cut inside it, and it keeps edges and corners. Directions the planes do not pin down
    (a flat or a cylindrical patch) stay at the mean; a point more than a cell from its mean falls back to it."""
    k = len(mean)  # e: face normals x 2 area; nf: the faces in cluster ids
    norm = np.linalg.norm(e, axis=1)
    ok = norm > 0
    n = np.zeros_like(e)
    n[ok] = e[ok] / norm[ok, None]
    w = 0.5 * norm
    d = -(n * v[f[:, 0]]).sum(axis=1)
    A = np.zeros((k, 3, 3))
    b = np.zeros((k, 3))
    for i in range(3):
        for j in range(i, 3):
            wq = w * n[:, i] * n[:, j]
            acc = sum(np.bincount(nf[:, c], weights=wq, minlength=k) for c in range(3))
            A[:, i, j] = acc
            A[:, j, i] = acc
        wb = w * n[:, i] * d
        b[:, i] = sum(np.bincount(nf[:, c], weights=wb, minlength=k) for c in range(3))
    lam, U = np.linalg.eigh(A)
    keep = lam > 1e-3 * lam[:, -1:]  # the directions the planes constrain
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    r = -b - np.einsum("kij,kj->ki", A, mean)  # solve A (x - mean) = -b - A mean in the constrained directions
    step = np.einsum("kij,kj,kj->ki", U, inv, np.einsum("kji,kj->ki", U, r))
    far = np.linalg.norm(step, axis=1) > cell
    step[far] = 0.0
    return mean + step


def cluster_simplify(vertices: np.ndarray, faces: np.ndarray, max_faces: int = RENDER_MAX_FACES,
                     max_tries: int = 12):
    """Vertex clustering: a mesh of at most ``max_faces`` faces with the silhouette of the original.

    Vertices are merged per cell of a uniform grid, and per direction of their normal (one of the six
    signed axes), so the two sides of a part thinner than a cell (a sheet, a leg) stay apart instead of
    collapsing to nothing; each cluster sits at the mean of its vertices. Faces whose corners merged
    and faces repeated are dropped. The cell is sized from the surface area, then grown (or shrunk)
    until the face count lands in [0.7, 1] x ``max_faces``. Pure numpy, about a second per million faces.
    Returns ``(vertices (V, 3) float64, faces (F, 3) int64)``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f
    used, f = np.unique(f, return_inverse=True)  # only the vertices the faces use
    v, f = v[used], f.reshape(-1, 3)
    # weld copies of a vertex (a triangle soup, texture seams) so that normals and clusters are shared
    lo = v.min(axis=0)
    q = np.floor((v - lo) / (float(np.ptp(v, axis=0).max() or 1.0) * 2.0**-20)).astype(np.int64)
    _, first, weld = np.unique((q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2], return_index=True, return_inverse=True)
    v, f = v[first], weld.ravel()[f]
    e = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # face normals x 2 area
    bucket = _normal_buckets(v, f, e)
    area = 0.5 * np.linalg.norm(e, axis=1).sum()
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    cell = max(math.sqrt(2.0 * area / max_faces), extent * 1e-6)
    best = None  # the grouping with the most faces <= max_faces
    coarsest = None
    for _ in range(max_tries):
        inverse, kept, k = _cluster(v, f, bucket, cell)
        if len(kept) <= max_faces:
            if best is None or len(kept) > len(best[1][1]):
                best = (cell, (inverse, kept, k))
            if len(kept) >= 0.7 * max_faces:
                break
        elif coarsest is None or len(kept) < len(coarsest[1][1]):
            coarsest = (cell, (inverse, kept, k))
        # faces ~ 1 / cell^2; aim at 85% of the limit
        cell *= math.sqrt(max(len(kept), 1) / (0.85 * max_faces))
    cell, (inverse, kept, k) = best if best is not None else coarsest
    count = np.bincount(inverse, minlength=k)
    mean = np.stack([np.bincount(inverse, weights=v[:, c], minlength=k) for c in range(3)], axis=1)
    mean /= np.maximum(count, 1)[:, None]
    points = _quadric_points(v, f, e, inverse[f], mean, cell)
    used, kept = np.unique(kept, return_inverse=True)
    return points[used], kept.reshape(-1, 3)


def _as_single_mesh(loaded, path: Path):
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            kinds = sorted({type(g).__name__ for g in loaded.geometry.values()})
            raise MeshError(f"{path}: contains no triangle mesh ({'found ' + ', '.join(kinds) if kinds else 'empty, or not a mesh file'})")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud):
        raise MeshError(f"{path}: is a point cloud with no faces; pfs needs a surface mesh")
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path}: not a triangle mesh (trimesh read a {type(loaded).__name__})")
    return loaded


def load_mesh(path: str | os.PathLike, up: str = DEFAULT_UP, max_faces: int = MAX_FACES) -> Mesh:
    """Load OBJ / PLY / STL / OFF / GLB / glTF, validate it and normalise it (see module doc)."""
    import trimesh

    p = Path(path)
    if not p.exists():
        raise MeshError(f"{p}: no such file")
    if p.is_dir():
        raise MeshError(f"{p}: is a folder, expected a mesh file ({', '.join(MESH_SUFFIXES)})")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{p}: unsupported mesh format {p.suffix or '(no suffix)'}; use one of {', '.join(MESH_SUFFIXES)}")
    if p.stat().st_size == 0:
        raise MeshError(f"{p}: is empty (0 bytes)")
    R_up = up_rotation(up)
    try:
        loaded = trimesh.load(str(p), process=False)
    except Exception as e:  # trimesh raises many kinds for broken files
        raise MeshError(f"{p}: cannot be read as {p.suffix[1:].upper()} ({type(e).__name__}: {str(e)[:120]})") from None
    tm = _as_single_mesh(loaded, p)
    n_faces = len(tm.faces)
    if len(tm.vertices) == 0 or n_faces == 0:
        raise MeshError(f"{p}: has no faces (is it a mesh? a text file with a mesh suffix reads as empty)")
    if n_faces > max_faces:
        raise MeshError(f"{p}: has {n_faces:,} faces, more than the limit {max_faces:,}; decimate it first")
    v = np.asarray(tm.vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise MeshError(f"{p}: {bad:,} of {len(v):,} vertices are NaN or infinite; fix or remove them")
    used = v[np.unique(np.asarray(tm.faces))]
    v_canon = used @ R_up.T
    lo, hi = v_canon.min(axis=0), v_canon.max(axis=0)
    center = (lo + hi) / 2.0
    radius = float(np.linalg.norm(v_canon - center, axis=1).max())
    if not radius > 1e-12:
        raise MeshError(f"{p}: all vertices coincide (zero size)")
    scale = 1.0 / radius
    T = np.eye(4)
    T[:3, :3] = R_up * scale
    T[:3, 3] = -center * scale
    tm = tm.copy()
    tm.apply_transform(T)
    has_color = getattr(tm.visual, "kind", None) in ("texture", "vertex", "face")
    return Mesh(str(p), tm, up, R_up, center, scale, file_sha256(p), has_color)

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
        """A pose of the ``norm`` mesh -> ``(R_obj2cam, t_obj2cam)`` of the file's mesh.

        ``t_norm2cam_orig_units``: where the norm origin (the bbox centre) sits in the camera,
        in the file's units. Returns t None when it is None.
        """
        R = np.asarray(R_norm2cam, dtype=np.float64) @ self.R_orig2canon
        if t_norm2cam_orig_units is None:
            return R, None
        t = np.asarray(t_norm2cam_orig_units, dtype=np.float64) - np.asarray(R_norm2cam) @ self.center_canon
        return R, t

    def pose_from_orig(self, R_obj2cam: np.ndarray, t_obj2cam: np.ndarray | None = None):
        """Inverse of :meth:`pose_to_orig`: a pose of the file's mesh -> pose of the norm mesh.

        Returns ``(R_norm2cam, t_center2cam)`` with t in the file's units (None if not given).
        """
        R_norm = np.asarray(R_obj2cam, dtype=np.float64) @ self.R_orig2canon.T
        if t_obj2cam is None:
            return R_norm, None
        return R_norm, np.asarray(t_obj2cam, dtype=np.float64) + R_norm @ self.center_canon

    def sample_points(self, n: int = 2500, seed: int = 0) -> np.ndarray:
        """``n`` points on the surface, norm frame, (n, 3) float32, reproducible for a seed."""
        import trimesh

        pts, _ = trimesh.sample.sample_surface(self.trimesh, n, seed=seed)
        return np.asarray(pts, dtype=np.float32)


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

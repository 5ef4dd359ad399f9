"""Symmetric shapes at prediction time (issue 30): one answer per equivalence class.

A shape's symmetry (:class:`pfs_cli.symmetry.Symmetries`, BOP style, the mesh file's frame) travels in
the shape embedding's meta as ``"symmetry": {source, kind, symmetries_continuous, symmetries_discrete}``
(:func:`pfs_cli.symmetry.symmetry_meta`; checked on load by :func:`pfs_cli.symmetry.check_symmetry_meta`). ``source`` says where it came
from: ``detected`` (:func:`pfs_cli.symmetry.detect_symmetries` on the mesh), ``file`` (``--symmetry
FILE``) or ``dataset`` (an evaluation's models_info.json). ``--symmetry none`` leaves it out.

A pose ``R`` (``R_norm2cam``) and ``R S`` for every member ``S`` of the group (norm-frame rotations) show
the same picture. :class:`Quotient` works on the classes, in closed form (no sampling of a continuous
axis): with a group ``{R_c(theta) R_d}`` (``R_d``: the identity and the discrete members; ``R_c``:
rotations about the continuous axis, if any), ``trace(A^T B R_c(theta) R_d)`` is
``c + a sin(theta) + b (1 - cos(theta))`` with a maximum at ``theta = atan2(a, -b)``, so the distance
of two classes and the member nearest a rotation are exact.

* **The canonical member** (what the record reports; docs/OUTPUT.md): of the class of the answer, the
  member nearest (geodesic distance) the fixed reference rotation :data:`R_REFERENCE`, the viewpoint
  (azimuth 0, elevation 0, in-plane 0). It depends only on the class, not on which member the network
  or the refinement happened to find; for a continuous symmetry about the up axis it is the member
  whose turn about that axis brings the camera nearest azimuth 0. A spherical shape's canonical
  member is the reference itself.
* **Alternatives**: each canonicalised; members of one class (symmetric distance below
  :data:`EQUIVALENT_DEG`) merged into the first, their scores added; then ordered by score.
* **The global search** (:func:`pfs_cli.predict.templates.search_bank`) keeps candidates whose classes
  lie ``min_sep_deg`` apart (:meth:`Quotient.distances_deg`): distinct classes, a quotient search.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import PfsError
from ..symmetry import check_symmetry_meta, symmetry_meta
from ..pose import Viewpoint, rotation_to_viewpoint, viewpoint_to_rotation

EQUIVALENT_DEG = 2.0  # two answers closer than this up to the symmetry are one answer
R_REFERENCE = viewpoint_to_rotation(Viewpoint(0.0, 0.0, 0.0))
MODES_HELP = "none, auto (detect it from the mesh) or a JSON file with symmetries_continuous / symmetries_discrete"


class SymmetryError(PfsError):
    """A symmetry file or field that cannot be used."""


def read_symmetry_file(path, per_object: bool = False, key=int):
    """``--symmetry FILE``: a JSON object with the two BOP keys (one mesh), or with ``per_object``
    ``{obj_id: {symmetries_continuous, symmetries_discrete}}`` (a models_info-like file) ->
    a :class:`pfs_cli.symmetry.Symmetries` or ``{obj_id: Symmetries}``; ``key``: the objects' key type (int:
    BOP's obj_ids; str: a synthetic test set's mesh ids). Problems: one SymmetryError line."""
    from ..symmetry import Symmetries

    path = Path(path)
    if not path.is_file():
        raise SymmetryError(f"--symmetry {path}: no such file (give {MODES_HELP})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise SymmetryError(f"{path}: not valid JSON ({type(e).__name__}: {str(e)[:80]})") from None

    def one(d, where):
        if not isinstance(d, dict) or not ({"symmetries_continuous", "symmetries_discrete"} & set(d)):
            raise SymmetryError(f"{path}: {where}expected an object with symmetries_continuous and/or "
                                "symmetries_discrete (BOP's models_info form)")
        problem = check_symmetry_meta({"source": "file", "kind": "", "symmetries_continuous": [],
                                       "symmetries_discrete": [], **d})
        if problem:
            raise SymmetryError(f"{path}: {where}the symmetry {problem}")
        return Symmetries.from_dict(d)

    if not per_object:
        return one(data, "")
    if not isinstance(data, dict) or not data:
        raise SymmetryError(f"{path}: expected {{obj_id: {{symmetries_continuous, symmetries_discrete}}}}")
    out = {}
    for k, v in data.items():
        try:
            oid = key(k)
        except ValueError:
            raise SymmetryError(f"{path}: object key {k!r} is not an integer obj_id") from None
        out[oid] = one(v, f"object {oid}: ")
    return out


def parse_mode(text: str | None, per_object: bool = False, key=int):
    """``--symmetry``: ``"auto"``, ``"none"``, or the file's Symmetries (``{obj_id: Symmetries}`` with
    ``per_object``, keys of type ``key``)."""
    text = "auto" if text is None else str(text)
    if text in ("auto", "none"):
        return text
    return read_symmetry_file(text, per_object=per_object, key=key)


def resolve(mode, mesh) -> dict | None:
    """The ``symmetry`` meta of ``mesh`` (a loaded Mesh or None) under a :func:`parse_mode` mode: None for
    ``none`` (or ``auto`` without a mesh), the detected symmetry for ``auto``, the file's for a file."""
    from ..symmetry import Symmetries, detect_symmetries

    if isinstance(mode, Symmetries):
        return symmetry_meta(mode, "file")
    if mode == "auto" and mesh is not None:
        return symmetry_meta(detect_symmetries(mesh), "detected")
    return None


def apply_to_embedding(emb, mode, mesh=None) -> None:
    """Set an embedding's symmetry by mode: ``none`` drops it, ``auto`` keeps the one it holds (else
    detects it from ``mesh``), a file's replaces it."""
    if mode == "none":
        emb.meta.pop("symmetry", None)
    elif mode != "auto" or "symmetry" not in emb.meta:
        found = resolve(mode, mesh)
        if found is not None:
            emb.meta["symmetry"] = found


def record_symmetry(meta) -> dict | None:
    """The record's ``symmetry``: the embedding's, or None when it has none or the shape is not symmetric."""
    if not meta or not (meta.get("symmetries_continuous") or meta.get("symmetries_discrete")):
        return None
    return {k: meta[k] for k in ("source", "kind", "symmetries_continuous", "symmetries_discrete")}


def _skew(a) -> np.ndarray:
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=np.float64)


class Quotient:
    """The classes of rotations ``R_norm2cam`` under a shape's symmetry group (norm frame)."""

    def __init__(self, discrete: np.ndarray, axis: np.ndarray | None = None, spherical: bool = False):
        self.discrete = np.asarray(discrete, dtype=np.float64).reshape(-1, 3, 3)  # identity first
        self.axis = None if axis is None else np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
        self.spherical = bool(spherical)
        self.K = None if self.axis is None else _skew(self.axis)

    @classmethod
    def of(cls, meta, R_orig2canon) -> Quotient | None:
        """The quotient of an embedding's ``symmetry`` meta (None when absent or not symmetric)."""
        from ..symmetry import Symmetries

        if record_symmetry(meta) is None:
            return None
        sym = Symmetries.from_dict(meta)
        Ru = np.asarray(R_orig2canon, dtype=np.float64)
        disc = [np.eye(3)] + [Ru @ np.asarray(d, float).reshape(4, 4)[:3, :3] @ Ru.T for d in sym.discrete]
        axis = None if not sym.continuous else Ru @ np.asarray(sym.continuous[0]["axis"], dtype=np.float64)
        return cls(np.stack(disc), axis, spherical=len(sym.continuous) >= 2)

    def _best(self, A: np.ndarray, Bs: np.ndarray):
        """For each ``B`` of ``Bs`` [N, 3, 3]: the largest ``trace(A^T B S)`` over the group, the index of
        the discrete member and the continuous angle that reach it."""
        M = np.einsum("dij,kj,nkl->ndil", self.discrete, A, Bs)  # R_d A^T B: trace(M R_c) = trace(A^T B R_c R_d)
        tr = np.trace(M, axis1=2, axis2=3)
        theta = np.zeros_like(tr)
        if self.K is not None:
            a = np.einsum("ndij,ji->nd", M, self.K)
            b = np.einsum("ndij,ji->nd", M, self.K @ self.K)
            theta = np.arctan2(a, -b)
            tr = tr + b + np.hypot(a, b)
        d = np.argmax(tr, axis=1)
        n = np.arange(len(Bs))
        return tr[n, d], d, theta[n, d]

    def member(self, d: int, theta: float) -> np.ndarray:
        S = self.discrete[d]
        if self.K is None:
            return S
        from ..pose import axis_angle_to_rotation

        return axis_angle_to_rotation(self.axis, math.degrees(theta)) @ S

    def distances_deg(self, A, Bs) -> np.ndarray:
        """The geodesic distance (degrees) of ``A``'s class to each of ``Bs`` [N, 3, 3]: min over S."""
        Bs = np.asarray(Bs, dtype=np.float64).reshape(-1, 3, 3)
        if self.spherical:
            return np.zeros(len(Bs))
        tr, _, _ = self._best(np.asarray(A, dtype=np.float64), Bs)
        return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))

    def distance_deg(self, A, B) -> float:
        return float(self.distances_deg(A, B)[0])

    def canonical(self, R) -> np.ndarray:
        """The class member of ``R`` nearest :data:`R_REFERENCE` (the record's rule)."""
        R = np.asarray(R, dtype=np.float64)
        if self.spherical:
            return R_REFERENCE.copy()
        _, d, theta = self._best(R_REFERENCE, R[None])
        return R @ self.member(int(d[0]), float(theta[0]))

    def canonical_viewpoint(self, vp: Viewpoint) -> Viewpoint:
        return rotation_to_viewpoint(self.canonical(viewpoint_to_rotation(vp)))

    def merge_alternatives(self, alternatives: list[dict], top_k: int) -> list[dict]:
        """Alternatives ``[{"viewpoint", "score"}]`` canonicalised, one per class (scores of a class added),
        best first, at most ``top_k``."""
        kept, rots = [], []
        for alt in alternatives:
            R = self.canonical(viewpoint_to_rotation(Viewpoint.from_dict(alt["viewpoint"])))
            near = self.distances_deg(R, np.stack(rots)) if rots else np.zeros(0)
            hit = np.flatnonzero(near < EQUIVALENT_DEG)
            if hit.size:
                kept[int(hit[0])]["score"] += float(alt["score"])
                continue
            kept.append({**alt, "viewpoint": rotation_to_viewpoint(R).as_dict(), "score": float(alt["score"])})
            rots.append(R)
        kept.sort(key=lambda a: -a["score"])
        for a in kept:
            a["score"] = min(1.0, a["score"])
        return kept[:top_k]

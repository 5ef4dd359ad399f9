"""Shape embeddings: encode a mesh once, predict many times (``pfs embed-shape``).

An embedding file is a NumPy ``.npz`` read with ``allow_pickle=False`` (no code runs on
load) holding ``feature`` (float32, the shape encoder's output: ``(D,)``, or ``(T, D)`` with one row
per test-time-augmentation transform listed in ``meta["tta"]``, row 0 the untransformed shape) and
``meta`` (UTF-8 JSON):
the mesh's sha256, path, up axis and normalisation (so poses can be reported in the
mesh file's frame without the mesh), the weights' name and sha256, the encoder and the
view layout, and ``feature_sha256``: the sha256 of the feature's float32 little-endian bytes
(:func:`feature_sha256`). ``predict`` refuses an embedding made with other weights.

:func:`load_embedding` checks every field before anything uses it, so a hand-edited or corrupt file is
one :class:`EmbeddingError` naming the file (exit 1), never a crash or a meaningless pose: the meta's
structure and types (mesh path, sha256, up axis and face count; the normalisation's proper rotation,
which is the up axis' rotation, its centre and positive scale; the weights' name and sha256; the
encoder, the view layout, the point count; the TTA transforms, row 0 the plain shape), the feature's
shape against the TTA rows and the views, its values (finite, within a plausible magnitude:
:data:`FEATURE_ABS_MAX`, :data:`FEATURE_RMS_MIN`) and its sha256. Files written before the hash was
recorded lack ``feature_sha256``: they still load (everything else is checked); a hash that is there and
does not match the feature is refused ("edited or corrupt"). The optional ``symmetry`` object
(issue 30: ``{source, kind, symmetries_continuous, symmetries_discrete}``, the mesh file's frame, BOP
style; :func:`pfs_cli.symmetry.check_symmetry_meta`) is checked when present; files without it load. The meta is not hashed: its fields are
checked one by one instead. What only the weights know (the feature's length) is checked by
:meth:`pfs_cli.predict.Predictor.check_embedding`.

The optional template bank (``template_features`` float16 and ``meta["templates"]``; see
:class:`TemplateBank`): :data:`BANK_FORMAT` ``pfs-templates/2`` may store one row per symmetry class of
templates (``template_classes``: int32 [E * A], each template's row; ``meta["templates"]["symmetry"]``: the
symmetry the classes were made with) and is expanded to one row per template on load. Files of
``pfs-templates/1`` (one row per template, before classes) still load; any other is one line.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import write_npz_atomic
from .errors import PfsError
from .mesh import UP_AXES, up_rotation

EMBEDDING_FORMAT = "pfs-embedding/1"
ENCODERS = ("mv", "pc", "none")
FEATURE_SHA256_KEY = "feature_sha256"
# Plausible values of an encoder's output: the shipped model's largest |value| is about 60 and
# random-init models' about 1, so 1e4 leaves a wide margin while a feature scaled up by hand (which
# saturates the softmax: confidence 1.0 and a meaningless pose) is refused; a row whose RMS is below
# FEATURE_RMS_MIN is zeros, no encoder's output.
FEATURE_ABS_MAX = 1e4
FEATURE_RMS_MIN = 1e-6
_HEX64 = re.compile(r"[0-9a-f]{64}")


class EmbeddingError(PfsError):
    """An embedding file that cannot be used with these weights."""


BANK_FORMAT = "pfs-templates/2"  # /2: optional symmetry classes (template_classes); /1 files still load
BANK_FORMATS_READ = ("pfs-templates/1", BANK_FORMAT)


@dataclass
class TemplateBank:
    """The refinement's templates of one shape (:mod:`pfs_cli.predict.templates` makes and searches them):
    grey renders at a grid of viewpoints (in-plane 0), kept as their unit score features."""

    azimuths_deg: np.ndarray  # [A] the azimuth ring, ascending, evenly spaced over 360
    elevations_deg: np.ndarray  # [E] ascending
    features: np.ndarray  # [E * A, D] float16, unit rows, elevation-major (row e * A + a)
    # BANK_FORMAT, the scorer ("comparator" or "match features"), the comparator's sha256 (or None),
    # distance_radii and render_px of the renders, features_sha256
    meta: dict
    # [E * A] int: for each template, the row of its symmetry class's representative (the only one rendered;
    # the others carry its features), or None: every template rendered (an asymmetric shape, a /1 file).
    # The meta then holds "symmetry" ({symmetries_continuous, symmetries_discrete}: what the classes were
    # made with) and "class_tol_deg".
    classes: np.ndarray | None = field(default=None, repr=False, compare=False)
    # the shape's symmetry classes (pfs_cli.predict.symmetric.Quotient), set by the predictor before a search so
    # that its candidates are distinct classes; not saved (the embedding's meta "symmetry" is)
    quotient: object | None = field(default=None, repr=False, compare=False)

    @property
    def n_templates(self) -> int:
        return int(self.features.shape[0])

    @property
    def n_rendered(self) -> int:
        """How many templates were rendered: one per class (all of them without classes)."""
        return self.n_templates if self.classes is None else int(np.unique(self.classes).size)

    def stored(self) -> tuple[np.ndarray, np.ndarray | None]:
        """What a file holds: the representatives' rows and each template's row among them (None: all rows)."""
        if self.classes is None:
            return self.features, None
        reps, index = np.unique(self.classes, return_inverse=True)
        return self.features[reps], index.astype(np.int32)


def features_sha256(features: np.ndarray) -> str:
    """sha256 of a template bank's float16 little-endian C-order bytes."""
    return hashlib.sha256(np.ascontiguousarray(features, dtype="<f2").tobytes()).hexdigest()


def classes_sha256(index: np.ndarray) -> str:
    """sha256 of a bank's template -> row index (int32 little-endian)."""
    return hashlib.sha256(np.ascontiguousarray(index, dtype="<i4").tobytes()).hexdigest()


@dataclass
class ShapeEmbedding:
    feature: np.ndarray | None  # (D,) or (T, D) with meta["tta"] float32; None for the shape-less encoder
    meta: dict
    mesh: object | None = field(default=None, repr=False)  # the Mesh, when made in this process or reloaded
    path: Path | None = field(default=None, compare=False)  # the file it was loaded from, if any
    # warnings already printed about it (Predictor.check_embedding warns once, not once per call)
    warned: set = field(default_factory=set, repr=False, compare=False)
    # the refinement's template bank, when made (pfs_cli.predict.templates); saved in the file beside the feature
    templates: TemplateBank | None = field(default=None, repr=False, compare=False)
    # banks at the other camera distances of the refinement's config (RefineConfig.bank_distances_radii), by
    # distance, made when a photo first needs one; not saved
    banks_by_distance: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def weights_sha256(self) -> str:
        return self.meta["weights"]["sha256"]

    @property
    def mesh_frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(R_orig2canon, center_canon, scale)`` of the mesh normalisation."""
        n = self.meta["normalisation"]
        return np.asarray(n["R_orig2canon"], float), np.asarray(n["center_canon"], float), float(n["scale"])


def embedding_meta(mesh, weights_id: dict, config) -> dict:
    """The meta of an embedding of ``mesh`` (a loaded Mesh) by these weights. ``mesh`` None: an embedding
    made from given views or points of no known mesh file (an evaluation's cache): ``mesh`` is None and
    the normalisation the identity, so poses stay in the normalised frame; such an embedding lives in
    memory only (:func:`load_embedding` refuses a file without a mesh)."""
    if mesh is None:
        mesh_meta, norm = None, {"R_orig2canon": np.eye(3).tolist(), "center_canon": [0.0, 0.0, 0.0], "scale": 1.0}
    else:
        mesh_meta = {"path": str(Path(mesh.path).resolve()), "sha256": mesh.sha256, "up": mesh.up,
                     "faces": int(len(mesh.faces))}
        norm = {"R_orig2canon": mesh.R_orig2canon.tolist(), "center_canon": [float(v) for v in mesh.center_canon],
                "scale": float(mesh.scale)}
    return {
        "format": EMBEDDING_FORMAT,
        "mesh": mesh_meta,
        "normalisation": norm,
        "weights": dict(weights_id),
        "encoder": config.encoder,
        "views": {
            "azimuths_deg": list(config.view_azimuths_deg),
            "elevations_deg": list(config.view_elevations_deg),
            "size_px": config.view_size_px,
            "style": config.view_style,
        },
        "n_points": config.n_points,
    }


def feature_sha256(feature: np.ndarray | None) -> str:
    """sha256 of a feature's float32 little-endian C-order bytes (of no bytes for the shape-less encoder)."""
    data = b"" if feature is None else np.ascontiguousarray(feature, dtype="<f4").tobytes()
    return hashlib.sha256(data).hexdigest()


def save_embedding(emb: ShapeEmbedding, path: str | os.PathLike) -> Path:
    """Write atomically (temp file + rename), recording the feature's sha256 in the meta."""
    path = Path(path)
    if path.suffix != ".npz":
        raise EmbeddingError(f"{path}: embedding files end in .npz; choose an .npz output path")
    feature = np.zeros(0, np.float32) if emb.feature is None else np.asarray(emb.feature, np.float32)
    meta_dict = {**emb.meta, FEATURE_SHA256_KEY: feature_sha256(feature)}
    arrays = {"feature": feature}
    if emb.templates is not None:
        b = emb.templates
        rows, index = b.stored()
        meta_dict["templates"] = {**b.meta, "format": BANK_FORMAT, "features_sha256": features_sha256(rows),
                                  "azimuths_deg": [float(a) for a in b.azimuths_deg],
                                  "elevations_deg": [float(e) for e in b.elevations_deg]}
        meta_dict["templates"].pop("classes_sha256", None)
        arrays["template_features"] = np.ascontiguousarray(rows, dtype=np.float16)
        if index is not None:
            meta_dict["templates"]["classes_sha256"] = classes_sha256(index)
            arrays["template_classes"] = np.ascontiguousarray(index, dtype=np.int32)
    else:
        meta_dict.pop("templates", None)
    arrays["meta"] = np.frombuffer(json.dumps(meta_dict).encode("utf-8"), dtype=np.uint8)
    write_npz_atomic(path, arrays, compressed=False)
    return path


class _Invalid(Exception):
    """One problem of an embedding file (load_embedding adds the file and the fix)."""


def load_embedding(path: str | os.PathLike) -> ShapeEmbedding:
    """Read and check an embedding file (see the module doc); every problem is one EmbeddingError line."""
    path = Path(path)
    if not path.is_file():
        raise EmbeddingError(f"{path}: no such embedding file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("feature", "meta", "template_features", "template_classes") if k in z.files}
    except Exception as e:
        raise EmbeddingError(f"{path}: not a pfs embedding file ({type(e).__name__}); make one with `pfs embed-shape`") from None
    if "meta" not in arrays:
        raise EmbeddingError(f"{path}: not a pfs embedding file (no meta array); make one with `pfs embed-shape`")
    raw_meta = arrays["meta"]
    try:
        if raw_meta.dtype != np.uint8 or raw_meta.ndim != 1:
            raise ValueError(f"{raw_meta.dtype} array of shape {list(raw_meta.shape)}")
        meta = json.loads(raw_meta.tobytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:
        raise EmbeddingError(f"{path}: its meta is not UTF-8 JSON ({type(e).__name__}); "
                             f"re-create it with `pfs embed-shape MESH --out {path}`") from None
    if not isinstance(meta, dict) or meta.get("format") != EMBEDDING_FORMAT:
        raise EmbeddingError(f"{path}: not a {EMBEDDING_FORMAT} file; make one with `pfs embed-shape`")
    try:
        if "feature" not in arrays:
            raise _Invalid("it has no feature array")
        _check_meta(meta)
        feature = _check_feature(arrays["feature"], meta)
        templates = _check_templates(arrays.get("template_features"), meta, arrays.get("template_classes"))
    except _Invalid as e:
        raise EmbeddingError(f"{path}: {e}; re-create it with `pfs embed-shape MESH --out {path}`") from None
    return ShapeEmbedding(None if feature.size == 0 else feature, meta, path=path, templates=templates)


# -- checks ----------------------------------------------------------------------------------------

def _is_number(v) -> bool:
    """A finite JSON number (not a bool; an int too large for a float is not finite)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _is_int(v, least: int = 1) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= least


def _entry(d: dict, key: str, where: str):
    if key not in d:
        raise _Invalid(f"its meta lacks {where}{key}")
    return d[key]


def _object(meta: dict, key: str) -> dict:
    v = _entry(meta, key, "")
    if not isinstance(v, dict):
        raise _Invalid(f"its meta {key} is {type(v).__name__}, not an object")
    return v


def _numbers(v, n: int | None = None) -> bool:
    return isinstance(v, list) and (n is None or len(v) == n) and all(_is_number(x) for x in v)


def _check_meta(meta: dict) -> None:
    mesh = _object(meta, "mesh")
    if not isinstance(p := _entry(mesh, "path", "mesh."), str) or not p:
        raise _Invalid(f"its mesh.path {p!r} is not a file path")
    if not isinstance(s := _entry(mesh, "sha256", "mesh."), str) or not _HEX64.fullmatch(s):
        raise _Invalid(f"its mesh.sha256 {str(s)[:70]!r} is not 64 lowercase hex digits")
    up = _entry(mesh, "up", "mesh.")
    if up not in UP_AXES:
        raise _Invalid(f"its mesh.up {str(up)[:20]!r} is not one of {', '.join(UP_AXES)}")
    if not _is_int(faces := _entry(mesh, "faces", "mesh.")):
        raise _Invalid(f"its mesh.faces {str(faces)[:20]!r} is not a positive whole number")

    norm = _object(meta, "normalisation")
    R = _entry(norm, "R_orig2canon", "normalisation.")
    if not (isinstance(R, list) and len(R) == 3 and all(_numbers(r, 3) for r in R)):
        raise _Invalid("its normalisation.R_orig2canon is not a 3x3 matrix of finite numbers")
    R = np.asarray(R, float)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise _Invalid("its normalisation.R_orig2canon is not a proper rotation (orthonormal, det +1)")
    if not np.allclose(R, up_rotation(up), atol=1e-6):
        raise _Invalid(f"its normalisation.R_orig2canon is not the rotation of its up axis {up}")
    if not _numbers(_entry(norm, "center_canon", "normalisation."), 3):
        raise _Invalid("its normalisation.center_canon is not 3 finite numbers")
    scale = _entry(norm, "scale", "normalisation.")
    if not (_is_number(scale) and scale > 0):
        raise _Invalid(f"its normalisation.scale {str(scale)[:20]} is not a finite number > 0")

    weights = _object(meta, "weights")
    if not isinstance(name := _entry(weights, "name", "weights."), str) or not name:
        raise _Invalid(f"its weights.name {str(name)[:70]!r} is not a name")
    if not isinstance(s := _entry(weights, "sha256", "weights."), str) or not _HEX64.fullmatch(s):
        raise _Invalid(f"its weights.sha256 {str(s)[:70]!r} is not 64 lowercase hex digits")
    if "kind" in weights and not isinstance(weights["kind"], str):
        raise _Invalid("its weights.kind is not a string")

    encoder = _entry(meta, "encoder", "")
    if encoder not in ENCODERS:
        raise _Invalid(f"its encoder {str(encoder)[:20]!r} is not one of {', '.join(ENCODERS)}")
    views = _object(meta, "views")
    az, el = _entry(views, "azimuths_deg", "views."), _entry(views, "elevations_deg", "views.")
    if not (_numbers(az) and az and _numbers(el, len(az))):
        raise _Invalid("its views.azimuths_deg and views.elevations_deg are not two equally long lists of finite numbers")
    if not _is_int(size := _entry(views, "size_px", "views.")):
        raise _Invalid(f"its views.size_px {str(size)[:20]!r} is not a positive whole number")
    if not isinstance(style := _entry(views, "style", "views."), str):
        raise _Invalid(f"its views.style {str(style)[:20]!r} is not a string")
    if not _is_int(n := _entry(meta, "n_points", "")):
        raise _Invalid(f"its n_points {str(n)[:20]!r} is not a positive whole number")

    if "tta" in meta:
        from .tta import TTA_TRANSFORMS

        tta = meta["tta"]
        if encoder != "mv":
            raise _Invalid(f"it lists test-time transforms, which encoder {encoder} does not use")
        if not isinstance(tta, list) or not tta or not all(
                isinstance(t, list) and len(t) == 2 and _is_number(t[0]) and isinstance(t[1], bool) for t in tta):
            raise _Invalid("its tta is not a list of [shift_deg, mirrored] pairs")
        pairs = [(float(s), f) for s, f in tta]
        if any(t not in TTA_TRANSFORMS for t in pairs) or len(set(pairs)) != len(pairs) or pairs[0] != (0.0, False):
            raise _Invalid(f"its tta {str(tta)[:80]} is not distinct pfs test-time transforms with [0, false] first")
    if "symmetry" in meta:  # optional (files written before issue 30 have none)
        from .symmetry import check_symmetry_meta

        problem = check_symmetry_meta(meta["symmetry"])
        if problem:
            raise _Invalid(f"its symmetry {problem}")
    if FEATURE_SHA256_KEY in meta:
        s = meta[FEATURE_SHA256_KEY]
        if not isinstance(s, str) or not _HEX64.fullmatch(s):
            raise _Invalid(f"its {FEATURE_SHA256_KEY} {str(s)[:70]!r} is not 64 lowercase hex digits")


def _check_feature(raw: np.ndarray, meta: dict) -> np.ndarray:
    """The feature as float32, checked against the (already checked) meta."""
    if raw.dtype.kind != "f":
        raise _Invalid(f"its feature is a {raw.dtype} array, not float32 numbers")
    with np.errstate(over="ignore"):
        feature = np.asarray(raw, np.float32)
    encoder = meta["encoder"]
    rows = len(meta.get("tta") or [])
    if encoder == "none":
        if feature.size:
            raise _Invalid(f"its encoder is none (no shape feature), but it holds a feature of shape {list(feature.shape)}")
    elif feature.size == 0 or feature.ndim != (2 if rows else 1) or (rows and feature.shape[0] != rows):
        raise _Invalid(f"its feature has shape {list(feature.shape)}, which does not fit its "
                       f"{rows or 'no'} test-time transforms")
    n_views = len(meta["views"]["azimuths_deg"])
    if encoder == "mv" and feature.shape[-1] % n_views:
        raise _Invalid(f"its feature has {feature.shape[-1]} values per row, not a multiple of its {n_views} views")
    recorded = meta.get(FEATURE_SHA256_KEY)
    if recorded is not None and feature_sha256(feature) != recorded:
        raise _Invalid(f"its feature does not match the {FEATURE_SHA256_KEY} recorded when it was written "
                       "(edited or corrupt)")
    if feature.size:
        bad = int(feature.size - np.isfinite(feature).sum())
        if bad:
            raise _Invalid(f"its feature holds {bad} NaN or infinite value(s)")
        top = float(np.abs(feature).max())
        if top > FEATURE_ABS_MAX:
            raise _Invalid(f"its feature reaches |{top:.3g}|, beyond the {FEATURE_ABS_MAX:g} of any encoder's output")
        rms = np.sqrt(np.mean(np.square(np.atleast_2d(feature).astype(np.float64)), axis=1))
        if rms.min() < FEATURE_RMS_MIN:
            raise _Invalid(f"its feature has a row of zeros (RMS {rms.min():.3g}), no encoder's output")
    return feature


def _check_templates(raw: np.ndarray | None, meta: dict, index: np.ndarray | None = None) -> TemplateBank | None:
    """The template bank of a file (None when it holds none), checked against ``meta["templates"]``; a bank
    stored per symmetry class (``index``: each template's row) comes back expanded to one row per template."""
    t = meta.get("templates")
    if raw is None and t is None:
        if index is not None:
            raise _Invalid("it has template classes but no template bank")
        return None
    if raw is None or not isinstance(t, dict):
        raise _Invalid("its template bank lacks its " + ("features" if raw is None else "meta entry"))
    if t.get("format") not in BANK_FORMATS_READ:
        raise _Invalid(f"its templates are {t.get('format')!r}, not one of {', '.join(BANK_FORMATS_READ)} "
                       "(made by another version of pfs)")
    az, el = t.get("azimuths_deg"), t.get("elevations_deg")
    if not (_numbers(az) and az and _numbers(el) and el):
        raise _Invalid("its templates' azimuths_deg and elevations_deg are not lists of finite numbers")
    n = len(az) * len(el)
    per_class = index is not None or "classes_sha256" in t or t.get("symmetry") is not None
    if per_class:
        if t.get("format") != BANK_FORMAT or index is None:
            raise _Invalid("its template bank's symmetry classes are incomplete (template_classes, classes_sha256 "
                           f"and symmetry go together, format {BANK_FORMAT})")
        if index.dtype != np.int32 or index.ndim != 1 or index.shape[0] != n:
            raise _Invalid(f"its template_classes are a {index.dtype} array of shape {list(index.shape)}, not int32 [{n}]")
    rows = n if not per_class else raw.shape[0] if raw.ndim == 2 else -1
    if raw.dtype != np.float16 or raw.ndim != 2 or raw.shape[0] != rows or raw.shape[1] < 1 or rows < 1:
        raise _Invalid(f"its template features are a {raw.dtype} array of shape {list(raw.shape)}, not float16 "
                       f"[{n if not per_class else 'classes'}, D]")
    if not np.isfinite(raw).all():
        raise _Invalid("its template features hold NaN or infinite values")
    norms = np.linalg.norm(raw.astype(np.float32), axis=1)
    if np.abs(norms - 1.0).max() > 1e-2:
        raise _Invalid("its template features are not unit rows")
    if t.get("features_sha256") != features_sha256(raw):
        raise _Invalid("its template features do not match the features_sha256 recorded when it was written "
                       "(edited or corrupt)")
    classes = None
    if per_class:
        if t.get("classes_sha256") != classes_sha256(index):
            raise _Invalid("its template_classes do not match the classes_sha256 recorded when it was written "
                           "(edited or corrupt)")
        if index.min() < 0 or index.max() >= rows or np.unique(index).size != rows:
            raise _Invalid(f"its template_classes do not use each of its {rows} rows")
        sym = t.get("symmetry")
        if not isinstance(sym, dict) or not isinstance(sym.get("symmetries_continuous"), list) \
                or not isinstance(sym.get("symmetries_discrete"), list):
            raise _Invalid("its templates' symmetry is not {symmetries_continuous, symmetries_discrete}")
        first = np.full(rows, n)
        np.minimum.at(first, index, np.arange(n))
        classes, raw = first[index], raw[index]  # each template: its representative's row and features
    for key in ("scorer", "distance_radii", "render_px"):
        if key not in t:
            raise _Invalid(f"its templates lack {key}")
    return TemplateBank(np.asarray(az, float), np.asarray(el, float), raw, dict(t), classes)


def is_embedding_path(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() == ".npz"

"""Shape embeddings: encode a mesh once, predict many times (``pfs embed-shape``).

An embedding file is a NumPy ``.npz`` read with ``allow_pickle=False`` (no code runs on
load) holding ``feature`` (float32, the shape encoder's output: ``(D,)``, or ``(T, D)`` with one row
per test-time-augmentation transform listed in ``meta["tta"]``, row 0 the untransformed shape) and
``meta`` (UTF-8 JSON):
the mesh's sha256, path, up axis and normalisation (so poses can be reported in the
mesh file's frame without the mesh), the weights' name and sha256, the encoder and the
view layout. ``predict`` refuses an embedding made with other weights.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import write_atomic
from .errors import PfsError

EMBEDDING_FORMAT = "pfs-embedding/1"


class EmbeddingError(PfsError):
    """An embedding file that cannot be used with these weights."""


@dataclass
class ShapeEmbedding:
    feature: np.ndarray | None  # (D,) or (T, D) with meta["tta"] float32; None for the shape-less encoder
    meta: dict
    mesh: object | None = field(default=None, repr=False)  # the Mesh, when made in this process or reloaded

    @property
    def weights_sha256(self) -> str:
        return self.meta["weights"]["sha256"]

    @property
    def mesh_frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(R_orig2canon, center_canon, scale)`` of the mesh normalisation."""
        n = self.meta["normalisation"]
        return np.asarray(n["R_orig2canon"], float), np.asarray(n["center_canon"], float), float(n["scale"])


def embedding_meta(mesh, weights_id: dict, config) -> dict:
    return {
        "format": EMBEDDING_FORMAT,
        "mesh": {"path": str(Path(mesh.path).resolve()), "sha256": mesh.sha256, "up": mesh.up, "faces": int(len(mesh.faces))},
        "normalisation": {
            "R_orig2canon": mesh.R_orig2canon.tolist(),
            "center_canon": [float(v) for v in mesh.center_canon],
            "scale": float(mesh.scale),
        },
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


def save_embedding(emb: ShapeEmbedding, path: str | os.PathLike) -> Path:
    """Write atomically (temp file + rename)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise EmbeddingError(f"{path}: embedding files end in .npz; choose an .npz output path")
    feature = np.zeros(0, np.float32) if emb.feature is None else np.asarray(emb.feature, np.float32)
    meta = np.frombuffer(json.dumps(emb.meta).encode("utf-8"), dtype=np.uint8)
    write_atomic(path, lambda f: np.savez(f, feature=feature, meta=meta), mode="wb")
    return path


def load_embedding(path: str | os.PathLike) -> ShapeEmbedding:
    path = Path(path)
    if not path.is_file():
        raise EmbeddingError(f"{path}: no such embedding file")
    try:
        with np.load(path, allow_pickle=False) as z:
            feature = np.asarray(z["feature"], np.float32)
            meta = json.loads(bytes(z["meta"]).decode("utf-8"))
    except Exception as e:
        raise EmbeddingError(f"{path}: not a pfs embedding file ({type(e).__name__}); make one with `pfs embed-shape`") from None
    if not isinstance(meta, dict) or meta.get("format") != EMBEDDING_FORMAT:
        raise EmbeddingError(f"{path}: not a {EMBEDDING_FORMAT} file; make one with `pfs embed-shape`")
    rows = len(meta.get("tta") or [])
    if feature.size and (feature.ndim != (2 if rows else 1) or (rows and feature.shape[0] != rows)):
        raise EmbeddingError(f"{path}: its feature has shape {list(feature.shape)}, which does not fit its "
                             f"{rows or 'no'} test-time transforms; re-run `pfs embed-shape`")
    return ShapeEmbedding(None if feature.size == 0 else feature, meta)


def is_embedding_path(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() == ".npz"

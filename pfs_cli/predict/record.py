"""The ``pfs-pose/1`` record of one image (docs/OUTPUT.md, docs/pose.schema.json), and boxes files.

:func:`pose_record` turns a :class:`pfs_cli.predict.predictor.PoseEstimate` into the JSON object that
``pfs predict`` writes; :func:`read_boxes_file` reads the ``--boxes`` file of a folder run.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import PfsError
from ..pose import CONVENTION_ID

if TYPE_CHECKING:
    from ..camera import Intrinsics
    from .predictor import PoseEstimate

RECORD_SCHEMA = "pfs-pose/1"


def pose_record(est: PoseEstimate, *, image: str, image_size, mesh_source: dict, weights_id: dict, bbox_source: str,
                intrinsics: Intrinsics | None, intrinsics_source: str | None, up: str, timing_ms: dict) -> dict:
    """The ``pfs-pose/1`` record of one image (docs/OUTPUT.md, docs/pose.schema.json)."""
    return {
        "schema": RECORD_SCHEMA,
        "image": image,
        "image_size": [int(image_size[0]), int(image_size[1])],
        **mesh_source,
        "up": up,
        "bbox": [float(v) for v in est.bbox],
        "bbox_source": bbox_source,
        "viewpoint": est.viewpoint.as_dict(),
        "confidence": {k: None if v is None else float(v) for k, v in est.confidence.items()},
        "alternatives": est.alternatives,
        "refinement": est.refinement,
        "symmetry": est.symmetry,
        "frame": est.frame,
        "R_obj2cam": np.asarray(est.R_orig2cam).tolist(),
        "t_obj2cam": None if est.t_orig2cam is None else [float(v) for v in est.t_orig2cam],
        "t_note": est.t_note,
        "translation": est.translation,
        "intrinsics": None if intrinsics is None else intrinsics.as_dict(),
        "intrinsics_source": intrinsics_source,
        "weights": weights_id,
        "convention": CONVENTION_ID,
        "timing_ms": {k: round(float(v), 2) for k, v in timing_ms.items()},
    }


class BoxesError(PfsError):
    """A boxes file (JSON or CSV) that cannot be read."""


def read_boxes_file(path: Path) -> dict[str, tuple]:
    """``{image file name: (x, y, w, h)}`` from JSON (``{"a.jpg": [x, y, w, h]}``) or CSV (``a.jpg,x,y,w,h``)."""
    import csv
    import json

    if not path.is_file():
        raise BoxesError(f"{path}: no such boxes file")
    out = {}
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise ValueError("expected an object {image: [x, y, w, h]}")
            items = data.items()
        else:
            rows = [r for r in csv.reader(path.read_text().splitlines()) if r and not r[0].startswith("#")]
            if rows and rows[0][0].strip().lower() in ("image", "file", "name"):
                rows = rows[1:]
            items = [(r[0], r[1:5]) for r in rows]
        for name, box in items:
            vals = [float(v) for v in box]
            if len(vals) != 4:
                raise ValueError(f"{name}: expected 4 numbers")
            out[Path(str(name).strip()).name] = tuple(vals)
    except (ValueError, IndexError, UnicodeDecodeError) as e:
        raise BoxesError(f"{path}: cannot read boxes ({e}); use JSON {{\"img.jpg\": [x, y, w, h]}} or CSV img.jpg,x,y,w,h") from None
    return out

"""``pfs eval bop --box detect``: every instance's box found in its photo from the object's mesh, and scored.

Each instance (a photo and the object it shows) is localised with :class:`pfs_cli.predict.localise.Localiser`
and the object's template bank; the pose is then predicted in the detected box (also when the localiser says
"not found": its best box), and the box is compared with the ground-truth visible box (``bbox_visib``).
Summary keys (docs/EVAL.md), overall and per object: ``box_recall_iou50`` (% of instances whose detected box
has IoU >= 0.5 with the visible box), ``median_box_iou``, ``found_pct`` (% the localiser reported found),
``localise_s_per_instance``.
"""

from __future__ import annotations

import time

import numpy as np

DETECT_BOX = "detect"  # the --box value
RECALL_IOU = 0.5


def locate_instances(insts, predictor, embeddings: dict, meshes: dict, progress=None, config=None) -> dict:
    """{instance index: (Localisation, IoU with the visible box)} for BOP instances; ``embeddings`` and ``meshes``
    per obj_id. Each photo is read once."""
    from collections import defaultdict

    from ..camera import box_iou
    from ..images import load_image
    from ..predict.localise import Localiser, bank_for_localising
    from .bop_format import BopError

    loc = Localiser(predictor.refiner, config)
    banks = {o: bank_for_localising(predictor, e, meshes[o]) for o, e in embeddings.items()}
    by_image = defaultdict(list)
    for k, inst in enumerate(insts):
        by_image[inst.rgb_path].append(k)
    out, done = {}, 0
    for path, ks in by_image.items():
        try:
            im = load_image(path)
        except ValueError as e:
            raise BopError(str(e)) from None
        for k in ks:
            o = insts[k].obj_id
            r = loc.locate(im, banks[o], meshes[o])
            out[k] = (r, box_iou(r.bbox_xywh, insts[k].bbox_xywh) if r.bbox_xywh is not None else 0.0)
            done += 1
            if progress:
                progress(done, len(insts))
    return out


def record_fields(found) -> dict:
    """The per-instance ``localisation`` object of the report: the localiser's result and the box IoU."""
    r, iou = found
    return {**r.as_dict(), "bbox_xywh": None if r.bbox_xywh is None else [round(float(v), 2) for v in r.bbox_xywh],
            "iou_visib": round(float(iou), 4)}


def box_metrics(records: list[dict]) -> dict:
    """``box_recall_iou50``, ``median_box_iou``, ``found_pct`` and the mean localisation time of records."""
    ls = [r["localisation"] for r in records if r.get("localisation") is not None]
    if not ls:
        return {}
    ious = np.array([x["iou_visib"] for x in ls], dtype=np.float64)
    return {"box_recall_iou50": round(100.0 * float((ious >= RECALL_IOU).mean()), 2),
            "median_box_iou": round(float(np.median(ious)), 4),
            "found_pct": round(100.0 * float(np.mean([bool(x["found"]) for x in ls])), 2),
            "localise_s_per_instance": round(float(np.mean([x["seconds"] for x in ls])), 3)}


def add_box_metrics(summary: dict, records: list[dict], eval_ids) -> None:
    """Put :func:`box_metrics` into a method's summary, overall and in each ``per_object`` entry."""
    summary.update(box_metrics(records))
    per = summary.get("per_object")
    if isinstance(per, dict):
        for o in eval_ids:
            entry = per.get(str(o), per.get(o))
            if isinstance(entry, dict):
                entry.update(box_metrics([r for r in records if r["obj_id"] == o]))


def timed_locate(insts, predictor, embeddings, meshes, timing: dict, progress=None) -> dict:
    """:func:`locate_instances`, its time added to ``timing['localise_s']``."""
    t0 = time.perf_counter()
    out = locate_instances(insts, predictor, embeddings, meshes, progress)
    timing["localise_s"] = time.perf_counter() - t0
    return out

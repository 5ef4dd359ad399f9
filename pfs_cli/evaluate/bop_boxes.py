"""Boxes for a BOP evaluation read from a file, and their assignment to the ground-truth instances.

The box source of :func:`pfs_cli.evaluate.bop_format.load_bop_dataset` is ``gt_visib``, ``gt_obj`` or
such a file: a detector's boxes (BOP's detection format is accepted as is), each given to the
ground-truth instance of its image and object that it overlaps most.
"""

from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

from ..camera import box_iou
from .bop_format import BopError, BopInstance, parse_box, read_json

DETECTION_MATCH_IOU = 0.1  # a box from a file is given to the GT instance it overlaps most, if IoU >= this


def read_box_file(path: str | os.PathLike) -> list[dict]:
    """A JSON file of boxes: a list (or ``{"boxes": [...]}``) of
    ``{scene_id, im_id | image_id, obj_id | category_id, bbox | bbox_xywh: [x, y, w, h], score?, gt_index?}``
    (BOP's detection format is accepted as is). Returns normalised dicts."""
    path = Path(path)
    data = read_json(path, "the boxes to evaluate with")
    if isinstance(data, dict) and isinstance(data.get("boxes"), list):
        data = data["boxes"]
    if not isinstance(data, list):
        raise BopError(f"{path}: expected a list of boxes {{scene_id, im_id, obj_id, bbox}}")
    out = []
    for n, d in enumerate(data):
        where = f"box {n}"
        if not isinstance(d, dict):
            raise BopError(f"{path}: {where}: expected an object")
        try:
            scene = int(d["scene_id"])
            im = int(d["im_id"] if "im_id" in d else d["image_id"])
            obj = int(d["obj_id"] if "obj_id" in d else d["category_id"])
        except (KeyError, TypeError, ValueError):
            raise BopError(f"{path}: {where}: needs integer scene_id, im_id (or image_id), obj_id (or category_id)") from None
        raw = d.get("bbox", d.get("bbox_xywh"))
        if raw is None:
            raise BopError(f"{path}: {where}: has no bbox [x, y, w, h]")
        bbox = parse_box(raw, path, where, "bbox")
        if bbox is None:
            continue
        score = float(d["score"]) if d.get("score") is not None else None
        gi = int(d["gt_index"]) if d.get("gt_index") is not None else None
        out.append({"scene_id": scene, "im_id": im, "obj_id": obj, "bbox": bbox, "score": score, "gt_index": gi})
    return out


def assign_file_boxes(instances: list[BopInstance], boxes: list[dict]) -> list[BopInstance]:
    """Give each GT instance a box from the file: by ``gt_index`` when given, else the best-IoU box
    (boxes taken by decreasing score; an instance with no box of IoU >= DETECTION_MATCH_IOU gets None)."""
    by_img = defaultdict(list)
    for i, inst in enumerate(instances):
        by_img[(inst.scene_id, inst.im_id, inst.obj_id)].append(i)
    chosen: dict[int, tuple] = {}
    ranked = sorted(boxes, key=lambda b: -(b["score"] if b["score"] is not None else 0.0))
    for b in ranked:
        cands = [i for i in by_img.get((b["scene_id"], b["im_id"], b["obj_id"]), []) if i not in chosen]
        if b["gt_index"] is not None:
            cands = [i for i in cands if instances[i].gt_index == b["gt_index"]]
            if cands:
                chosen[cands[0]] = (b["bbox"], b["score"])
            continue
        best, best_iou = None, DETECTION_MATCH_IOU
        for i in cands:
            ref = instances[i].bbox_visib or instances[i].bbox_obj
            iou = box_iou(b["bbox"], ref) if ref is not None else (1.0 if len(cands) == 1 else 0.0)
            if iou >= best_iou:
                best, best_iou = i, iou
        if best is not None:
            chosen[best] = (b["bbox"], b["score"])
    out = []
    for i, inst in enumerate(instances):
        bb, sc = chosen.get(i, (None, None))
        out.append(replace(inst, bbox_xywh=bb, box_score=sc))
    return out

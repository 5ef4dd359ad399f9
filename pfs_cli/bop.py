"""BOP-format datasets: reading, and the evaluation harness ``run_bop_eval``.

Dataset layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/models/models_info.json          {obj_id: {diameter, min_x, ..., symmetries_discrete?}}
    <root>/models/obj_XXXXXX.ply            meshes, model units (mm), Z up
    <root>/models_eval/obj_XXXXXX.ply       optional resampled meshes: the points of ADD
    <root>/<split>/<scene>/scene_gt.json     {im_id: [{obj_id, cam_R_m2c (9, row-major), cam_t_m2c (3)}]}
    <root>/<split>/<scene>/scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, visib_fract, ...}]}
    <root>/<split>/<scene>/scene_camera.json {im_id: {cam_K (9, row-major), ...}}
    <root>/<split>/<scene>/rgb/XXXXXX.png    (or .jpg; ``gray/`` for grey-only datasets)

Frames: BOP's ``cam_R_m2c``/``cam_t_m2c`` are :mod:`pfs_cli.pose`'s ``R_obj2cam``/``t_obj2cam``
of the model file's frame (``orig``) in an OpenCV camera, t in mm. Ground-truth rotations are
projected to SO(3) on reading. Predictions are asked *with* the image intrinsics, so the
predictor returns egocentric ``R_obj2cam`` of the same file frame: both sides are compared in
that one frame. Meshes are loaded with ``up='z'`` (BOP models are Z up) whatever the CLI default.

Errors in the dataset raise :class:`BopError`, one line naming the file and the problem.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import evaluate as ev
from .errors import PfsError
from .pose import axis_angle_to_rotation, project_to_so3

BOX_SOURCES = ("gt_visib", "gt_obj")  # or a path to a JSON file of boxes
ROTATION_TOLERANCE = 0.05  # max |R R^T - I| accepted in cam_R_m2c before projection to SO(3)
DETECTION_MATCH_IOU = 0.1  # a box from a file is given to the GT instance it overlaps most, if IoU >= this
CONTINUOUS_SYMMETRY_STEP_DEG = 5.0  # continuous symmetries are sampled at this step for the rotation error
RGB_DIRS = ("rgb", "gray")
RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")
MAX_ADD_POINTS = 5000  # ADD(-S) uses at most this many model points (evenly strided), for speed

# progress(stage, done, total): stage is "embed", "predict" (instances done) or "report"
ProgressFn = Callable[[str, int, int], None]


class BopError(PfsError):
    """A BOP dataset folder that cannot be used; the message names the file and the problem."""


# --- data ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BopObject:
    """One object model of a BOP dataset (model units: mm)."""

    obj_id: int
    model_path: Path
    diameter: float
    symmetries: tuple  # of evaluate.Symmetry (R_sym, t_sym); discrete ones + sampled continuous ones
    eval_model_path: Path | None = None  # models_eval/obj_XXXXXX.ply when present (points of ADD)
    n_discrete_symmetries: int = 0
    n_continuous_symmetries: int = 0

    @property
    def symmetric(self) -> bool:
        """Symmetric objects are scored with ADD-S and the symmetry-aware rotation error."""
        return len(self.symmetries) > 0


@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance in one image."""

    scene_id: int
    im_id: int
    gt_index: int  # position in the image's scene_gt.json list
    obj_id: int
    R_obj2cam: np.ndarray  # (3, 3), projected to SO(3), model frame -> OpenCV camera
    t_obj2cam: np.ndarray  # (3,), mm
    K: np.ndarray  # (3, 3) intrinsics of this image
    rgb_path: Path
    bbox_xywh: tuple | None  # the box the predictor gets (from the chosen box source)
    bbox_obj: tuple | None = None
    bbox_visib: tuple | None = None
    visib_fract: float | None = None
    box_score: float | None = None  # score of a box read from a file
    R_orthonormality_error: float = 0.0  # max |R R^T - I| before projection

    @property
    def key(self) -> str:
        return f"{self.scene_id:06d}/{self.im_id:06d}/{self.gt_index}"


@dataclass
class BopDataset:
    """A read and filtered BOP split."""

    root: Path
    split: str
    objects: dict[int, BopObject]  # all objects with a model (not only the evaluated ones)
    instances: list[BopInstance]  # after filtering, each with a box
    eval_obj_ids: list[int]
    box_source: str
    min_visib: float
    stats: dict = field(default_factory=dict)  # counts of what the filters removed


# --- reading -------------------------------------------------------------------------------------


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise BopError(f"{path}: missing ({what})")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise BopError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BopError(f"{path}: cannot be read ({type(e).__name__}: {str(e)[:100]})") from None


def _numbers(value, n: int, path: Path, where: str, name: str) -> np.ndarray:
    """``value`` as ``n`` finite floats, else a BopError naming the field."""
    try:
        a = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise BopError(f"{path}: {where}: {name} must be {n} numbers, got {str(value)[:60]}") from None
    if a.size != n:
        raise BopError(f"{path}: {where}: {name} has {a.size} numbers, expected {n}")
    if not np.isfinite(a).all():
        raise BopError(f"{path}: {where}: {name} has non-finite values")
    return a


def _box(value, path: Path, where: str, name: str) -> tuple | None:
    """A BOP box [x, y, w, h] -> tuple of floats; None for BOP's "not visible" boxes (w or h <= 0)."""
    a = _numbers(value, 4, path, where, name)
    if a[2] <= 0 or a[3] <= 0:
        return None
    return tuple(float(v) for v in a)


def _obj_key(k: str, path: Path) -> int:
    try:
        return int(k)
    except ValueError:
        raise BopError(f"{path}: object key {k!r} is not an integer obj_id") from None


def read_models_info(root: str | os.PathLike) -> dict[int, BopObject]:
    """``models/models_info.json`` -> {obj_id: BopObject}. Objects whose .ply is missing are left out."""
    root = Path(root)
    path = root / "models" / "models_info.json"
    info = _read_json(path, "the object models' diameters and symmetries")
    if not isinstance(info, dict) or not info:
        raise BopError(f"{path}: expected a non-empty object {{obj_id: {{diameter: ...}}}}")
    out = {}
    for k, v in info.items():
        oid = _obj_key(k, path)
        where = f"object {oid}"
        if not isinstance(v, dict) or "diameter" not in v:
            raise BopError(f"{path}: {where}: has no 'diameter'")
        diameter = float(_numbers(v["diameter"], 1, path, where, "diameter")[0])
        if diameter <= 0:
            raise BopError(f"{path}: {where}: diameter must be > 0, got {diameter:g}")
        syms = []
        disc = v.get("symmetries_discrete", []) or []
        if not isinstance(disc, list):
            raise BopError(f"{path}: {where}: symmetries_discrete must be a list of 16-number matrices")
        for j, T in enumerate(disc):
            a = _numbers(T, 16, path, where, f"symmetries_discrete[{j}] (4x4 row-major)")
            R_s, t_s = ev.symmetry_from_4x4(a)
            if np.abs(R_s @ R_s.T - np.eye(3)).max() > ROTATION_TOLERANCE:
                raise BopError(f"{path}: {where}: symmetries_discrete[{j}] is not a rotation")
            syms.append((project_to_so3(R_s), t_s))
        cont = v.get("symmetries_continuous", []) or []
        n_steps = int(round(360.0 / CONTINUOUS_SYMMETRY_STEP_DEG))
        for j, c in enumerate(cont):
            if not isinstance(c, dict) or "axis" not in c:
                raise BopError(f"{path}: {where}: symmetries_continuous[{j}] must be {{axis, offset}}")
            axis = _numbers(c["axis"], 3, path, where, f"symmetries_continuous[{j}].axis")
            offset = _numbers(c.get("offset", [0, 0, 0]), 3, path, where, f"symmetries_continuous[{j}].offset")
            if np.linalg.norm(axis) < 1e-9:
                raise BopError(f"{path}: {where}: symmetries_continuous[{j}].axis is zero")
            base = list(syms) or []
            for s in range(1, n_steps):
                R_c = axis_angle_to_rotation(axis, 360.0 * s / n_steps)
                t_c = offset - R_c @ offset  # rotation about the axis through `offset`
                syms.append((R_c, t_c))
                syms += [(R_c @ R_d, R_c @ t_d + t_c) for R_d, t_d in base]
        model = root / "models" / f"obj_{oid:06d}.ply"
        ev_model = root / "models_eval" / f"obj_{oid:06d}.ply"
        out[oid] = BopObject(
            oid,
            model,
            diameter,
            tuple(syms),
            ev_model if ev_model.is_file() else None,
            len(disc),
            len(cont),
        )
    return out


def _rgb_path(scene_dir: Path, im_id: int) -> Path:
    for d in RGB_DIRS:
        for suf in RGB_SUFFIXES:
            p = scene_dir / d / f"{im_id:06d}{suf}"
            if p.is_file():
                return p
    raise BopError(f"{scene_dir / 'rgb' / f'{im_id:06d}.png'}: missing (image {im_id} of scene_gt.json)")


def _scene_dirs(split_dir: Path) -> list[Path]:
    scenes = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
    if not scenes:
        raise BopError(f"{split_dir}: no scene folders (expected numbered folders such as 000001/)")
    return scenes


def read_scene(scene_dir: Path, need_info: bool = True) -> list[BopInstance]:
    """All annotated instances of one scene, with ``bbox_xywh`` not yet chosen (None)."""
    scene_id = int(scene_dir.name)
    gt_path = scene_dir / "scene_gt.json"
    gt = _read_json(gt_path, "the ground-truth poses")
    cam_path = scene_dir / "scene_camera.json"
    cam = _read_json(cam_path, "the camera intrinsics cam_K per image")
    info_path = scene_dir / "scene_gt_info.json"
    info = _read_json(info_path, "boxes and visible fractions") if (need_info or info_path.is_file()) else None
    for path, d in ((gt_path, gt), (cam_path, cam), (info_path, info)):
        if d is not None and not isinstance(d, dict):
            raise BopError(f"{path}: expected an object keyed by image id, got a {type(d).__name__}")
    out = []
    for im_key, anns in gt.items():
        try:
            im_id = int(im_key)
        except ValueError:
            raise BopError(f"{gt_path}: image key {im_key!r} is not an integer image id") from None
        if not isinstance(anns, list):
            raise BopError(f"{gt_path}: image {im_id}: expected a list of instances")
        if im_key not in cam:
            raise BopError(f"{cam_path}: image {im_id} (listed in scene_gt.json) has no entry")
        if not isinstance(cam[im_key], dict) or "cam_K" not in cam[im_key]:
            raise BopError(f"{cam_path}: image {im_id}: has no cam_K")
        K = _numbers(cam[im_key]["cam_K"], 9, cam_path, f"image {im_id}", "cam_K").reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BopError(f"{cam_path}: image {im_id}: cam_K has non-positive focal lengths")
        infos = None
        if info is not None:
            infos = info.get(im_key)
            if not isinstance(infos, list) or len(infos) != len(anns):
                n = len(infos) if isinstance(infos, list) else 0
                raise BopError(
                    f"{info_path}: image {im_id}: {n} entries, but scene_gt.json lists {len(anns)} instances"
                )
        rgb = _rgb_path(scene_dir, im_id) if anns else None
        for j, a in enumerate(anns):
            where = f"image {im_id}, instance {j}"
            if not isinstance(a, dict) or not {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(a):
                raise BopError(f"{gt_path}: {where}: needs obj_id, cam_R_m2c and cam_t_m2c")
            R_raw = _numbers(a["cam_R_m2c"], 9, gt_path, where, "cam_R_m2c (3x3 row-major)").reshape(3, 3)
            t = _numbers(a["cam_t_m2c"], 3, gt_path, where, "cam_t_m2c")
            dev = float(np.abs(R_raw @ R_raw.T - np.eye(3)).max())
            if dev > ROTATION_TOLERANCE or np.linalg.det(R_raw) <= 0:
                raise BopError(
                    f"{gt_path}: {where}: cam_R_m2c is not a rotation (max |R R^T - I| = {dev:.3g}, "
                    f"det = {np.linalg.det(R_raw):.3g})"
                )
            bbox_obj = bbox_visib = visib = None
            if infos is not None:
                e = infos[j]
                if not isinstance(e, dict):
                    raise BopError(f"{info_path}: {where}: expected an object")
                if "bbox_obj" in e:
                    bbox_obj = _box(e["bbox_obj"], info_path, where, "bbox_obj")
                if "bbox_visib" in e:
                    bbox_visib = _box(e["bbox_visib"], info_path, where, "bbox_visib")
                if "visib_fract" in e:
                    visib = float(_numbers(e["visib_fract"], 1, info_path, where, "visib_fract")[0])
            out.append(
                BopInstance(
                    scene_id,
                    im_id,
                    j,
                    int(a["obj_id"]),
                    project_to_so3(R_raw),
                    t,
                    K,
                    rgb,
                    None,
                    bbox_obj,
                    bbox_visib,
                    visib,
                    None,
                    dev,
                )
            )
    return out


def _iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def read_box_file(path: str | os.PathLike) -> list[dict]:
    """A JSON file of boxes: a list (or ``{"boxes": [...]}``) of
    ``{scene_id, im_id | image_id, obj_id | category_id, bbox | bbox_xywh: [x, y, w, h], score?, gt_index?}``
    (BOP's detection format is accepted as is). Returns normalised dicts."""
    path = Path(path)
    data = _read_json(path, "the boxes to evaluate with")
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
        bbox = _box(raw, path, where, "bbox")
        if bbox is None:
            continue
        score = float(d["score"]) if d.get("score") is not None else None
        gi = int(d["gt_index"]) if d.get("gt_index") is not None else None
        out.append({"scene_id": scene, "im_id": im, "obj_id": obj, "bbox": bbox, "score": score, "gt_index": gi})
    return out


def _assign_file_boxes(instances: list[BopInstance], boxes: list[dict]) -> list[BopInstance]:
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
            iou = _iou(b["bbox"], ref) if ref is not None else (1.0 if len(cands) == 1 else 0.0)
            if iou >= best_iou:
                best, best_iou = i, iou
        if best is not None:
            chosen[best] = (b["bbox"], b["score"])
    out = []
    for i, inst in enumerate(instances):
        bb, sc = chosen.get(i, (None, None))
        out.append(replace(inst, bbox_xywh=bb, box_score=sc))
    return out


def load_bop_dataset(
    dataset_dir: str | os.PathLike,
    split: str = "test",
    objects: Iterable[int] | None = None,
    min_visib: float = 0.0,
    box: str | os.PathLike = "gt_visib",
) -> BopDataset:
    """Read a BOP split, choose each instance's box and filter.

    ``objects``: obj ids to evaluate (default: every object of models_info.json).
    ``min_visib``: keep instances with ``visib_fract >= min_visib``.
    ``box``: ``'gt_visib'``, ``'gt_obj'`` or the path of a JSON file of boxes (:func:`read_box_file`).
    Instances with no usable box are dropped (counted in ``stats['no_box']``).
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise BopError(f"{root}: no such dataset folder")
    if (root / "scene_gt.json").is_file():
        raise BopError(f"{root}: is a scene folder; pass the dataset root (the folder holding models/ and {split}/)")
    split_dir = root / split
    if not split_dir.is_dir():
        have = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != "models" and not p.name.startswith("models_"))
        raise BopError(f"{split_dir}: missing (split {split!r}; folders here: {', '.join(have) or 'none'})")
    if not (0.0 <= float(min_visib) <= 1.0):
        raise BopError(f"min_visib must be in [0, 1], got {min_visib}")
    box_str = str(box)
    box_file = None if box_str in BOX_SOURCES else Path(box_str)
    if box_file is not None and not box_file.is_file():
        raise BopError(f"{box_file}: missing (box source must be {' or '.join(BOX_SOURCES)} or a JSON file of boxes)")
    all_objects = read_models_info(root)
    if objects is None:
        eval_ids = sorted(all_objects)
    else:
        eval_ids = sorted({int(o) for o in objects})
        unknown = [o for o in eval_ids if o not in all_objects]
        if unknown:
            raise BopError(
                f"{root / 'models' / 'models_info.json'}: no object {', '.join(map(str, unknown))} "
                f"(objects: {', '.join(map(str, sorted(all_objects)))})"
            )
    for o in eval_ids:
        if not all_objects[o].model_path.is_file():
            raise BopError(f"{all_objects[o].model_path}: missing (the model of object {o}, listed in models_info.json)")
    need_info = box_file is None or min_visib > 0
    instances = []
    for scene_dir in _scene_dirs(split_dir):
        instances += read_scene(scene_dir, need_info=need_info)
    stats = {"n_annotated": len(instances)}
    wanted = set(eval_ids)
    kept = [i for i in instances if i.obj_id in wanted]
    stats["other_objects"] = len(instances) - len(kept)
    if min_visib > 0:
        n = len(kept)
        kept = [i for i in kept if i.visib_fract is not None and i.visib_fract >= min_visib]
        stats["below_min_visib"] = n - len(kept)
    else:
        stats["below_min_visib"] = 0
    if box_file is not None:
        kept = _assign_file_boxes(kept, read_box_file(box_file))
    else:
        kept = [replace(i, bbox_xywh=i.bbox_visib if box_str == "gt_visib" else i.bbox_obj) for i in kept]
    n = len(kept)
    kept = [i for i in kept if i.bbox_xywh is not None and min(i.bbox_xywh[2:]) >= 2.0]  # < 2 px: unusable
    stats["no_box"] = n - len(kept)
    stats["n_instances"] = len(kept)
    stats["max_R_orthonormality_error"] = max((i.R_orthonormality_error for i in instances), default=0.0)
    if not kept:
        raise BopError(
            f"{split_dir}: no instances left after filtering ({stats['n_annotated']} annotated; "
            f"{stats['other_objects']} of other objects, {stats['below_min_visib']} with visib_fract < {min_visib:g}, "
            f"{stats['no_box']} without a box from {box_str}); lower --min-visib or check --objects"
        )
    return BopDataset(root, split, all_objects, kept, [o for o in eval_ids if any(i.obj_id == o for i in kept)], box_str, float(min_visib), stats)


def load_model_points(obj: BopObject, max_points: int = MAX_ADD_POINTS) -> np.ndarray:
    """The points of ADD(-S), model units: models_eval's vertices if present, else the model's vertices."""
    import trimesh

    path = obj.eval_model_path or obj.model_path
    try:
        m = trimesh.load(str(path), process=False, force="mesh")
        v = np.asarray(m.vertices, dtype=np.float64)
    except Exception as e:
        raise BopError(f"{path}: cannot be read ({type(e).__name__}: {str(e)[:100]})") from None
    if v.ndim != 2 or len(v) == 0:
        raise BopError(f"{path}: has no vertices")
    if len(v) > max_points:
        v = v[:: int(math.ceil(len(v) / max_points))]
    return v


# --- the harness ---------------------------------------------------------------------------------


@dataclass
class _Method:
    name: str
    predictor: object
    shape: str  # "own": each instance gets its object's embedding; "random": another object's
    embeddings: dict = field(default_factory=dict)


def _as_estimate_fields(est, inst: BopInstance, intr) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Read a PoseEstimate: egocentric R (file frame), t (mm or None), and the extra fields to record."""
    from .camera import allocentric_to_egocentric, bbox_center, ray_direction

    R = np.asarray(est.R_obj2cam, dtype=np.float64).reshape(3, 3)
    frame = getattr(est, "frame", "egocentric")
    if frame == "allocentric":  # should not happen with intrinsics given; convert along the box ray
        R = allocentric_to_egocentric(R, ray_direction(bbox_center(inst.bbox_xywh), intr.K))
    t = getattr(est, "t_obj2cam", None)
    t = None if t is None else np.asarray(t, dtype=np.float64).reshape(3)
    vp = getattr(est, "viewpoint", None)
    extra = {
        "frame": frame,
        "viewpoint": vp.as_dict() if hasattr(vp, "as_dict") else None,
        "confidence": dict(getattr(est, "confidence", None) or {}) or None,
        "t_source": getattr(est, "t_source", None) or getattr(est, "t_note", None),
    }
    return R, t, extra


def _gt_viewpoint(mesh, inst: BopInstance) -> dict:
    """The true allocentric viewpoint of the normalised mesh, along the ray through the box centre."""
    from .camera import bbox_center, egocentric_to_allocentric, ray_direction
    from .pose import rotation_to_viewpoint

    R_norm, _ = mesh.pose_from_orig(inst.R_obj2cam)
    ray = ray_direction(bbox_center(inst.bbox_xywh), inst.K)
    return rotation_to_viewpoint(egocentric_to_allocentric(R_norm, ray)).as_dict()


def _summaries(records: list[dict], objects: dict[int, BopObject], eval_ids: list[int]) -> dict:
    rot = [r["errors"]["rot_deg"] for r in records]
    add = [r["errors"]["add"] if r["errors"]["add"] is not None else math.nan for r in records]
    diam = [objects[r["obj_id"]].diameter for r in records]
    out = ev.summarize(rot, add, diam)
    per = {}
    for o in eval_ids:
        rs = [r for r in records if r["obj_id"] == o]
        s = ev.summarize(
            [r["errors"]["rot_deg"] for r in rs],
            [r["errors"]["add"] if r["errors"]["add"] is not None else math.nan for r in rs],
            objects[o].diameter,
        )
        s["symmetric"] = objects[o].symmetric
        s["add_metric"] = "ADD-S" if objects[o].symmetric else "ADD"
        s["diameter_mm"] = objects[o].diameter
        per[str(o)] = s
    out["per_object"] = per
    out["mean_over_objects"] = ev.mean_over_groups(per)
    return out


def _embed_all(methods: list[_Method], meshes: dict, wanted: dict, progress) -> None:
    """One embedding per (predictor, object), shared by the methods that use the same predictor."""
    jobs = list(dict.fromkeys((id(m.predictor), o) for m in methods for o in wanted[m.name]))
    by_id = {id(m.predictor): m.predictor for m in methods}
    cache = {}
    for n, (pid, o) in enumerate(jobs):
        cache[(pid, o)] = by_id[pid].embed_mesh(meshes[o])
        if progress:
            progress("embed", n + 1, len(jobs))
    for m in methods:
        m.embeddings = {o: cache[(id(m.predictor), o)] for o in wanted[m.name]}


def _predict_all(methods: list[_Method], insts: list[BopInstance], other: dict, images_per_batch: int, progress):
    """Run every method on every instance, ``images_per_batch`` photos at a time, each photo read once;
    one ``predict`` call per (method, embedding) per batch. Returns (estimates, intrinsics, timing)."""
    from .camera import Intrinsics
    from .images import load_image

    by_image: dict[Path, list[int]] = defaultdict(list)
    for k, inst in enumerate(insts):
        by_image[inst.rgb_path].append(k)
    paths = list(by_image)
    estimates: dict[str, dict[int, object]] = {m.name: {} for m in methods}
    intrinsics: dict[int, Intrinsics] = {}
    timing = {"read_images_s": 0.0, "predict_s": {m.name: 0.0 for m in methods}}
    done = 0
    step = max(1, int(images_per_batch))
    for s in range(0, len(paths), step):
        t0 = time.perf_counter()
        imgs = {}
        for p in paths[s : s + step]:
            try:
                imgs[p] = load_image(p)
            except ValueError as e:
                raise BopError(str(e)) from None
        ks = [k for p in imgs for k in by_image[p]]
        for k in ks:
            im = imgs[insts[k].rgb_path]
            intrinsics[k] = Intrinsics.from_K(insts[k].K, im.width, im.height)
        timing["read_images_s"] += time.perf_counter() - t0
        for m in methods:
            t0 = time.perf_counter()
            groups = defaultdict(list)
            for k in ks:
                groups[insts[k].obj_id if m.shape == "own" else other[k]].append(k)
            for emb_id, gks in groups.items():
                ests = list(
                    m.predictor.predict(
                        [imgs[insts[k].rgb_path] for k in gks],
                        [insts[k].bbox_xywh for k in gks],
                        m.embeddings[emb_id],
                        intrinsics=[intrinsics[k] for k in gks],
                        top_k=1,
                    )
                )
                if len(ests) != len(gks):
                    raise RuntimeError(f"predictor {m.name!r} returned {len(ests)} estimates for {len(gks)} boxes")
                estimates[m.name].update(zip(gks, ests))
            timing["predict_s"][m.name] += time.perf_counter() - t0
        done += len(ks)
        if progress:
            progress("predict", done, len(insts))
    return estimates, intrinsics, timing


def _score(inst: BopInstance, obj: BopObject, points: np.ndarray, est, intr, gt_viewpoint: dict, root: Path,
           shape_obj_id: int) -> dict:
    """The record of one instance: ids, box, ground truth, prediction and errors (JSON-ready)."""
    R, t, extra = _as_estimate_fields(est, inst, intr)
    rot_plain = ev.rotation_error_deg(R, inst.R_obj2cam)
    if obj.symmetric:
        rot = ev.symmetric_rotation_error_deg(R, inst.R_obj2cam, obj.symmetries)
        add = ev.adds_error(R, t, inst.R_obj2cam, inst.t_obj2cam, points)
    else:
        rot = rot_plain
        add = ev.add_error(R, t, inst.R_obj2cam, inst.t_obj2cam, points)
    return {
        "key": inst.key,
        "scene_id": inst.scene_id,
        "im_id": inst.im_id,
        "gt_index": inst.gt_index,
        "obj_id": inst.obj_id,
        "rgb_path": str(inst.rgb_path.relative_to(root)),
        "bbox_xywh": list(inst.bbox_xywh),
        "visib_fract": inst.visib_fract,
        "intrinsics": intr.as_dict(),
        "shape_obj_id": shape_obj_id,
        "gt": {"R_obj2cam": inst.R_obj2cam.tolist(), "t_obj2cam": inst.t_obj2cam.tolist(), "viewpoint": gt_viewpoint},
        "pred": {"R_obj2cam": R.tolist(), "t_obj2cam": None if t is None else t.tolist(), **extra},
        "errors": {
            "rot_deg": rot,
            "rot_plain_deg": rot_plain,
            "add": add if math.isfinite(add) else None,
            "add_metric": "ADD-S" if obj.symmetric else "ADD",
            "add_ok": bool(math.isfinite(add) and add < ev.ADD_DIAMETER_FRACTION * obj.diameter),
            "t_err": ev.translation_error(t, inst.t_obj2cam),
        },
    }


DEFAULT_T_SOURCE = (
    "predictor's t_obj2cam: estimated from the box, the intrinsics and the mesh size (the network predicts rotation only)"
)


def run_bop_eval(
    dataset_dir: str | os.PathLike,
    predictor,
    *,
    split: str = "test",
    objects: Iterable[int] | None = None,
    min_visib: float = 0.8,
    box: str | os.PathLike = "gt_visib",
    out_dir: str | os.PathLike | None = None,
    random_shape: bool = False,
    extra_predictors: dict | None = None,
    progress: ProgressFn | None = None,
    method_name: str = "pfs",
    images_per_batch: int = 64,
    seed: int = 0,
    contact_sheet_n: int = 6,
) -> dict:
    """Evaluate ``predictor`` (anything with ``embed_mesh(mesh)`` and
    ``predict(images, bboxes_xywh, embedding, intrinsics, top_k)``) on a BOP split; returns the summary.

    * Each object mesh is loaded once (``up='z'``) and embedded once per predictor; instances are
      batched per object, ``images_per_batch`` images at a time; each image is read once.
    * ``random_shape``: a baseline where every instance gets the embedding of ANOTHER object's mesh
      (chosen at random with ``seed`` among the dataset's other models).
    * ``extra_predictors``: ``{name: predictor}`` evaluated on the same instances (e.g. a shape-less model).
    * ``out_dir``: write report.json, report.md, plots and a contact sheet there (:mod:`pfs_cli.report`).
    * ``progress(stage, done, total)`` is called as work advances (stages: embed, predict, report).

    The summary's keys are documented in docs/EVAL.md (schema ``pfs-bop-eval-v1``); ``nan`` becomes None.
    """
    from .mesh import load_mesh
    from .report import jsonable

    t_start = time.perf_counter()
    timing: dict = {}
    ds = load_bop_dataset(dataset_dir, split=split, objects=objects, min_visib=min_visib, box=box)
    insts = ds.instances
    timing["read_dataset_s"] = time.perf_counter() - t_start

    methods = [_Method(method_name, predictor, "own")]
    notes = []
    pool = sorted(o for o, ob in ds.objects.items() if ob.model_path.is_file())
    if random_shape:
        if len(pool) < 2:
            notes.append("random_shape skipped: it needs at least 2 object models")
        else:
            methods.append(_Method("random_shape", predictor, "random"))
    for name, p in (extra_predictors or {}).items():
        if str(name) in {m.name for m in methods}:
            raise ValueError(f"extra predictor name {name!r} is already used")
        methods.append(_Method(str(name), p, "own"))
    other = {}  # random_shape: instance index -> the object whose mesh it is given
    if any(m.shape == "random" for m in methods):
        rng = np.random.default_rng(seed)
        for k, inst in enumerate(insts):
            choices = [o for o in pool if o != inst.obj_id]
            other[k] = int(choices[rng.integers(len(choices))])
    wanted = {m.name: ds.eval_obj_ids if m.shape == "own" else sorted(set(other.values())) for m in methods}

    t0 = time.perf_counter()
    need = sorted({o for ids in wanted.values() for o in ids})
    meshes = {o: load_mesh(ds.objects[o].model_path, up="z") for o in need}
    points = {o: load_model_points(ds.objects[o]) for o in ds.eval_obj_ids}
    timing["load_meshes_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _embed_all(methods, meshes, wanted, progress)
    timing["embed_s"] = time.perf_counter() - t0

    estimates, intrinsics, t_pred = _predict_all(methods, insts, other, images_per_batch, progress)
    timing.update(t_pred)

    t0 = time.perf_counter()
    gt_vp = [_gt_viewpoint(meshes[i.obj_id], i) for i in insts]
    records = {
        m.name: [
            _score(inst, ds.objects[inst.obj_id], points[inst.obj_id], estimates[m.name][k], intrinsics[k], gt_vp[k],
                   ds.root, inst.obj_id if m.shape == "own" else other[k])
            for k, inst in enumerate(insts)
        ]
        for m in methods
    }
    method_summaries = {m.name: _summaries(records[m.name], ds.objects, ds.eval_obj_ids) for m in methods}
    timing["metrics_s"] = time.perf_counter() - t0

    t_sources = sorted({r["pred"]["t_source"] for r in records[method_name] if r["pred"]["t_source"]})
    summary = {
        "schema": "pfs-bop-eval-v1",
        "dataset": str(ds.root),
        "split": ds.split,
        "method": method_name,
        "weights": getattr(predictor, "weights_id", None),
        "tta": getattr(predictor, "tta", None),
        "tta_passes": getattr(predictor, "tta_passes", None),
        "refine_comparator_sha256": getattr(predictor, "comparator_sha256", None)
        if getattr(predictor, "refine", False) else None,
        "refine": getattr(predictor, "refine", None),
        "crop_context": getattr(getattr(predictor, "config", None), "crop_context", None),
        "filter": {"objects": ds.eval_obj_ids, "min_visib": ds.min_visib},
        "box_source": ds.box_source,
        "frame": "egocentric R_obj2cam of the model file's frame (OpenCV camera); t in model units (mm)",
        "translation_source": ", ".join(t_sources) if t_sources else DEFAULT_T_SOURCE,
        "counts": ds.stats,
        **method_summaries[method_name],
        "baselines": {},
        "notes": notes,
    }
    for m in methods[1:]:
        summary["baselines"][m.name] = {
            "description": "the same predictor, each instance given another object's mesh"
            if m.shape == "random"
            else "an extra predictor, same instances",
            "weights": getattr(m.predictor, "weights_id", None),
            "tta": getattr(m.predictor, "tta", None),
            "tta_passes": getattr(m.predictor, "tta_passes", None),
            "refine": getattr(m.predictor, "refine", None),
            **method_summaries[m.name],
        }
    if out_dir is None:
        timing["total_s"] = time.perf_counter() - t_start
        timing["per_instance_ms"] = 1000.0 * timing["total_s"] / len(insts)
        summary["timing"] = timing
        return jsonable(summary)

    from .report import REPORT_JSON, REPORT_MD, bop_report_doc, markdown_report, write_figures, write_report

    t0 = time.perf_counter()
    files = write_figures(out_dir, summary, records, meshes=meshes, dataset_root=ds.root,
                          contact_sheet_n=contact_sheet_n, progress=progress)
    timing["report_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start
    timing["per_instance_ms"] = 1000.0 * timing["total_s"] / len(insts)
    summary["timing"] = timing
    summary["out_dir"] = str(out_dir)
    summary["files"] = {**files, "report_json": str(Path(out_dir) / REPORT_JSON), "report_md": str(Path(out_dir) / REPORT_MD)}
    summary = jsonable(summary)
    write_report(out_dir, bop_report_doc(summary, records), markdown_report(summary))
    return summary

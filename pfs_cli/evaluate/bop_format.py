"""BOP-format datasets: reading and validating (models_info, scenes, instances, model points).

Dataset layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/models/models_info.json          {obj_id: {diameter, min_x, ..., symmetries_discrete?}}
    <root>/models/obj_XXXXXX.ply            meshes, model units (mm), Z up
    <root>/models_eval/obj_XXXXXX.ply       optional resampled meshes: the points of ADD
    <root>/<split>/<scene>/scene_gt.json     {im_id: [{obj_id, cam_R_m2c (9, row-major), cam_t_m2c (3)}]}
    <root>/<split>/<scene>/scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, visib_fract, ...}]}
    <root>/<split>/<scene>/scene_camera.json {im_id: {cam_K (9, row-major), ...}}
    <root>/<split>/<scene>/rgb/XXXXXX.png    (or .jpg; ``gray/`` for grey-only datasets)

Frames: BOP's ``cam_R_m2c``/``cam_t_m2c`` are ``R_orig2cam``/``t_orig2cam`` (:class:`BopInstance`;
``R_obj2cam``/``t_obj2cam`` of a pfs-pose/1 record): the model file's frame (``orig``) in an OpenCV
camera, t in mm. Ground-truth rotations are
projected to SO(3) on reading. Ground-truth boxes (``scene_gt_info.json``) follow bop_toolkit's ``calc_2d_bbox``:
``w = x_max - x_min`` of the mask's pixel indices, one pixel short of the pfs box (``w`` counts the pixels, as
:func:`pfs_cli.camera.mask_to_bbox`); :func:`gt_box_from_bop` adds the pixel on reading, :func:`gt_box_to_bop`
takes it off on writing (a 60 px object's box one pixel short puts the translation 1.7% too far). Boxes read from a file and their assignment to instances:
:mod:`pfs_cli.evaluate.bop_boxes`; the evaluation harness: :mod:`pfs_cli.evaluate.bop`.

Errors in the dataset raise :class:`BopError`, one line naming the file and the problem.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import PfsError
from ..pose import project_to_so3
from ..symmetry import Symmetries
from .metrics import symmetry_from_4x4

BOX_SOURCES = ("gt_visib", "gt_obj")  # or a path to a JSON file of boxes
ROTATION_TOLERANCE = 0.05  # max |R R^T - I| accepted in cam_R_m2c before projection to SO(3)
CONTINUOUS_SYMMETRY_STEP_DEG = 5.0  # continuous symmetries are sampled at this step for the rotation error
RGB_DIRS = ("rgb", "gray")
RGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")
MAX_ADD_POINTS = 5000  # ADD(-S) uses at most this many model points (evenly strided), for speed


class BopError(PfsError):
    """A BOP dataset folder that cannot be used; the message names the file and the problem."""


# --- data ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BopObject:
    """One object model of a BOP dataset (model units: mm)."""

    obj_id: int
    model_path: Path
    diameter: float
    symmetries: tuple  # of metrics.Symmetry (R_sym, t_sym): the group's members but the identity (symmetry_pairs)
    eval_model_path: Path | None = None  # models_eval/obj_XXXXXX.ply when present (points of ADD)
    n_discrete_symmetries: int = 0
    n_continuous_symmetries: int = 0
    # the symmetry the metrics use (pfs_cli.symmetry.Symmetries, None: none) and where it came from: "dataset"
    # (models_info.json), "detected" (found in the mesh), "file" (--symmetry FILE) or "none"; pfs_cli.evaluate.bop
    # sets it per object by its --symmetry mode
    symmetry: object | None = None
    symmetry_source: str = "none"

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
    R_orig2cam: np.ndarray  # (3, 3), projected to SO(3), model file frame (orig) -> OpenCV camera (cam_R_m2c)
    t_orig2cam: np.ndarray  # (3,), mm (cam_t_m2c)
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


def read_json(path: Path, what: str):
    """The JSON of a dataset file (``what`` it holds, for the message), else one BopError naming the file."""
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


def parse_box(value, path: Path, where: str, name: str) -> tuple | None:
    """A BOP box [x, y, w, h] -> tuple of floats; None for BOP's "not visible" boxes (w or h <= 0)."""
    a = _numbers(value, 4, path, where, name)
    if a[2] <= 0 or a[3] <= 0:
        return None
    return tuple(float(v) for v in a)


def gt_box_from_bop(box_bop) -> tuple:
    """A ground-truth box of BOP (``w = x_max - x_min``, pixel indices) -> the pfs box (``w`` = pixels covered)."""
    x, y, w, h = (float(v) for v in box_bop)
    return x, y, w + 1.0, h + 1.0


def gt_box_to_bop(box_xywh) -> list:
    """The inverse of :func:`gt_box_from_bop`, for writing ``scene_gt_info.json`` (integers, as BOP has them)."""
    x, y, w, h = (int(round(float(v))) for v in box_xywh)
    return [x, y, w - 1, h - 1]


def _gt_box(value, path: Path, where: str, name: str) -> tuple | None:
    box = parse_box(value, path, where, name)
    return None if box is None else gt_box_from_bop(box)


def _obj_key(k: str, path: Path) -> int:
    try:
        return int(k)
    except ValueError:
        raise BopError(f"{path}: object key {k!r} is not an integer obj_id") from None


def read_models_info(root: str | os.PathLike) -> dict[int, BopObject]:
    """``models/models_info.json`` -> {obj_id: BopObject}. Objects whose .ply is missing are left out."""
    root = Path(root)
    path = root / "models" / "models_info.json"
    info = read_json(path, "the object models' diameters and symmetries")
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
        disc = v.get("symmetries_discrete", []) or []
        if not isinstance(disc, list):
            raise BopError(f"{path}: {where}: symmetries_discrete must be a list of 16-number matrices")
        for j, T in enumerate(disc):
            a = _numbers(T, 16, path, where, f"symmetries_discrete[{j}] (4x4 row-major)")
            R_s, _ = symmetry_from_4x4(a)
            if np.abs(R_s @ R_s.T - np.eye(3)).max() > ROTATION_TOLERANCE:
                raise BopError(f"{path}: {where}: symmetries_discrete[{j}] is not a rotation")
        cont = v.get("symmetries_continuous", []) or []
        for j, c in enumerate(cont):
            if not isinstance(c, dict) or "axis" not in c:
                raise BopError(f"{path}: {where}: symmetries_continuous[{j}] must be {{axis, offset}}")
            axis = _numbers(c["axis"], 3, path, where, f"symmetries_continuous[{j}].axis")
            _numbers(c.get("offset", [0, 0, 0]), 3, path, where, f"symmetries_continuous[{j}].offset")
            if np.linalg.norm(axis) < 1e-9:
                raise BopError(f"{path}: {where}: symmetries_continuous[{j}].axis is zero")
        sym = Symmetries.from_dict({"symmetries_continuous": cont, "symmetries_discrete": disc})
        model = root / "models" / f"obj_{oid:06d}.ply"
        ev_model = root / "models_eval" / f"obj_{oid:06d}.ply"
        out[oid] = BopObject(
            oid,
            model,
            diameter,
            symmetry_pairs(sym),
            ev_model if ev_model.is_file() else None,
            len(disc),
            len(cont),
            sym if sym.is_symmetric else None,
            "dataset" if sym.is_symmetric else "none",
        )
    return out


def symmetry_pairs(sym, step_deg: float = CONTINUOUS_SYMMETRY_STEP_DEG) -> tuple:
    """The members of a :class:`pfs_cli.symmetry.Symmetries` group other than the identity as metrics'
    ``(R_sym, t_sym)`` pairs, a continuous axis sampled every ``step_deg`` (``Symmetries.transforms``, BOP's
    discretisation), each rotation projected to SO(3); ``()`` for None."""
    if sym is None or not sym.is_symmetric:
        return ()
    return tuple((project_to_so3(T[:3, :3]), T[:3, 3].copy()) for T in sym.transforms(step_deg)[1:])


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
    gt = read_json(gt_path, "the ground-truth poses")
    cam_path = scene_dir / "scene_camera.json"
    cam = read_json(cam_path, "the camera intrinsics cam_K per image")
    info_path = scene_dir / "scene_gt_info.json"
    info = read_json(info_path, "boxes and visible fractions") if (need_info or info_path.is_file()) else None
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
                    bbox_obj = _gt_box(e["bbox_obj"], info_path, where, "bbox_obj")
                if "bbox_visib" in e:
                    bbox_visib = _gt_box(e["bbox_visib"], info_path, where, "bbox_visib")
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
    ``box``: ``'gt_visib'``, ``'gt_obj'`` or the path of a JSON file of boxes
    (:func:`pfs_cli.evaluate.bop_boxes.read_box_file`).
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
        from .bop_boxes import assign_file_boxes, read_box_file  # (bop_boxes builds on this module)

        kept = assign_file_boxes(kept, read_box_file(box_file))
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

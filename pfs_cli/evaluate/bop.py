"""The BOP evaluation harness ``run_bop_eval``: a predictor on a BOP split, with the paper's metrics.

The split is read by :mod:`pfs_cli.evaluate.bop_format` (boxes from a file: :mod:`pfs_cli.evaluate.bop_boxes`);
each object mesh is embedded once per predictor; every instance is predicted and scored through the
evaluation runner (:mod:`pfs_cli.evaluate.runner`) with :mod:`pfs_cli.evaluate.metrics`; the report files
are written by :mod:`pfs_cli.evaluate.report`.

Frames: predictions are asked *with* the image intrinsics, so the predictor returns the egocentric
``R_obj2cam`` of the model file's frame (``R_orig2cam``), the frame of BOP's ground truth: both sides are
compared in that one frame. Meshes are loaded with ``up='z'`` (BOP models are Z up) whatever the CLI default.
"""

from __future__ import annotations

import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from . import metrics as ev
from .confidence import confidence_metrics, write_confidence_figures
from ..predict.localise import LOCALISER_ID, localise_confidence
from .bop_detect import DETECT_BOX, add_box_metrics, record_fields, timed_locate
from .bop_format import BopError, BopInstance, BopObject, load_bop_dataset, load_model_points
from .runner import Method, Sample, run

# progress(stage, done, total): stage is "embed", "predict" (instances done) or "report"
ProgressFn = Callable[[str, int, int], None]

DEFAULT_T_SOURCE = (
    "predictor's t_obj2cam: estimated from the box, the intrinsics and the mesh size (the network predicts rotation only)"
)


def _estimate_fields(est) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """A PoseEstimate asked with intrinsics -> its egocentric ``R_orig2cam``, ``t_orig2cam`` (mm or None) and the
    fields recorded."""
    R_orig2cam = np.asarray(est.R_orig2cam, dtype=np.float64).reshape(3, 3)
    t_orig2cam = None if est.t_orig2cam is None else np.asarray(est.t_orig2cam, dtype=np.float64).reshape(3)
    extra = {
        "frame": est.frame,
        "viewpoint": est.viewpoint.as_dict(),
        "confidence": dict(est.confidence) or None,
        "confidence_features": getattr(est, "confidence_features", None),
        "t_source": est.t_note,
        "translation": getattr(est, "translation", None),
    }
    return R_orig2cam, t_orig2cam, extra


def _gt_viewpoint(mesh, inst: BopInstance) -> dict:
    """The true allocentric viewpoint of the normalised mesh, along the ray through the box centre."""
    from ..camera import bbox_center, egocentric_to_allocentric, ray_direction
    from ..pose import rotation_to_viewpoint

    R_norm2cam, _ = mesh.pose_to_norm_file_units(inst.R_orig2cam)
    ray = ray_direction(bbox_center(inst.bbox_xywh), inst.K)
    return rotation_to_viewpoint(egocentric_to_allocentric(R_norm2cam, ray)).as_dict()


def _overall(record: dict):
    """A record's ``confidence.overall`` (None when the predictor gave none)."""
    return (record["pred"].get("confidence") or {}).get("overall")


def _add_pct_box(records: list[dict], diameters) -> float:
    """ADD(-S)-0.1d (%) of the box's translations, before their refinement (records' ``errors.add_box``)."""
    return ev.add_accuracy_pct([math.nan if r["errors"]["add_box"] is None else r["errors"]["add_box"] for r in records],
                               diameters)


def _summaries(records: list[dict], objects: dict[int, BopObject], eval_ids: list[int], detected: dict) -> dict:
    rot = [r["errors"]["rot_deg"] for r in records]
    add = [r["errors"]["add"] if r["errors"]["add"] is not None else math.nan for r in records]
    diam = [objects[r["obj_id"]].diameter for r in records]
    out = ev.summarize(rot, add, diam)
    refined_t = any((r["pred"].get("translation") or {}).get("t_obj2cam_box") is not None for r in records)
    out["add_01d_box"] = _add_pct_box(records, diam) if refined_t else None  # --refine-translation: ADD without it
    out.update(confidence_metrics([_overall(r) for r in records], rot))
    per = {}
    for o in eval_ids:
        rs = [r for r in records if r["obj_id"] == o]
        s = ev.summarize(
            [r["errors"]["rot_deg"] for r in rs],
            [r["errors"]["add"] if r["errors"]["add"] is not None else math.nan for r in rs],
            objects[o].diameter,
        )
        c = confidence_metrics([_overall(r) for r in rs], [r["errors"]["rot_deg"] for r in rs])
        s.update({k: c[k] for k in ("confidence_auroc", "ece")})
        s["add_01d_box"] = _add_pct_box(rs, objects[o].diameter) if refined_t else None
        s["symmetric"] = objects[o].symmetric
        s["add_metric"] = "ADD-S" if objects[o].symmetric else "ADD"
        s["symmetry_source"] = objects[o].symmetry_source
        s["symmetry_kind"] = "none" if objects[o].symmetry is None else objects[o].symmetry.kind
        s["detected_kind"] = detected.get(o)
        s["diameter_mm"] = objects[o].diameter
        per[str(o)] = s
    out["per_object"] = per
    out["mean_over_objects"] = ev.mean_over_groups(per)
    return out


def resolve_symmetries(objects: dict[int, BopObject], meshes: dict, mode) -> tuple[dict[int, BopObject], dict]:
    """The objects with the symmetry the metrics (and the predictions) use, by ``--symmetry`` mode, and the
    kind detected in each mesh of ``meshes`` ({obj_id: Mesh}). ``auto``: the dataset's symmetries where
    models_info.json has them, else the detected ones; ``none``: none (plain rotation error, ADD); a
    ``{obj_id: Symmetries}`` (a FILE): those, objects absent from it none."""
    from dataclasses import replace

    from ..symmetry import detect_symmetries
    from .bop_format import symmetry_pairs

    out, detected = dict(objects), {}
    for o, mesh in meshes.items():
        ob, det = objects[o], detect_symmetries(mesh)
        detected[o] = det.kind
        if mode == "none":
            sym, src = None, "none"
        elif mode == "auto":
            sym, src = (ob.symmetry, "dataset") if ob.symmetry is not None else (det, "detected")
        else:
            sym, src = mode.get(o), "file"
        if sym is None or not sym.is_symmetric:
            sym, src = None, "none"
        out[o] = replace(ob, symmetries=symmetry_pairs(sym), symmetry=sym, symmetry_source=src)
    return out, detected


def _set_embedding_symmetry(methods: list[Method], objects: dict[int, BopObject]) -> None:
    """Each embedding carries its object's symmetry (source, kind, BOP lists): the predictions report one
    canonical member and search the quotient (pfs_cli.predict.symmetric)."""
    from ..symmetry import symmetry_meta

    for m in methods:
        for o, emb in m.embeddings.items():
            ob, meta = objects[o], getattr(emb, "meta", None)
            if not isinstance(meta, dict):  # a stand-in predictor's embedding (tests' oracles)
                continue
            if ob.symmetry is None:
                meta.pop("symmetry", None)
            else:
                meta["symmetry"] = symmetry_meta(ob.symmetry, ob.symmetry_source)


def _embed_all(methods: list[Method], meshes: dict, wanted: dict, progress) -> None:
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


def _photo_batches(insts: list[BopInstance], images_per_batch: int, timing: dict, boxes: dict | None = None):
    """The instances as runner samples (key: the instance's index; truth: the instance), ``images_per_batch``
    photos at a time, each photo read once; the reading time is added to ``timing['read_images_s']``."""
    from ..camera import Intrinsics
    from ..images import load_image

    by_image: dict[Path, list[int]] = defaultdict(list)
    for k, inst in enumerate(insts):
        by_image[inst.rgb_path].append(k)
    paths = list(by_image)
    step = max(1, int(images_per_batch))
    for s in range(0, len(paths), step):
        t0 = time.perf_counter()
        batch = []
        for p in paths[s : s + step]:
            try:
                im = load_image(p)
            except ValueError as e:
                raise BopError(str(e)) from None
            for k in by_image[p]:
                i = insts[k]
                box = i.bbox_xywh if not boxes or boxes.get(k) is None else boxes[k]  # --box detect: the found box
                batch.append(Sample(k, im, box, i, i.obj_id, Intrinsics.from_K(i.K, im.width, im.height)))
        timing["read_images_s"] += time.perf_counter() - t0
        yield batch


def _score(inst: BopInstance, obj: BopObject, points: np.ndarray, est, intr, gt_viewpoint: dict, root: Path,
           shape_obj_id: int) -> dict:
    """The record of one instance: ids, box, ground truth, prediction and errors (JSON-ready)."""
    R_orig2cam, t_orig2cam, extra = _estimate_fields(est)
    rot_plain = ev.rotation_error_deg(R_orig2cam, inst.R_orig2cam)
    rot = ev.symmetric_rotation_error_deg(R_orig2cam, inst.R_orig2cam, obj.symmetries) if obj.symmetric else rot_plain
    add_fn = ev.adds_error if obj.symmetric else ev.add_error
    add = add_fn(R_orig2cam, t_orig2cam, inst.R_orig2cam, inst.t_orig2cam, points)
    # the box's translation before its refinement (pfs_cli.predict.translation): ADD(-S) with and without it
    t_box = (extra["translation"] or {}).get("t_obj2cam_box")
    add_box = add if t_box is None else add_fn(R_orig2cam, np.asarray(t_box), inst.R_orig2cam, inst.t_orig2cam, points)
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
        "gt": {"R_obj2cam": inst.R_orig2cam.tolist(), "t_obj2cam": inst.t_orig2cam.tolist(), "viewpoint": gt_viewpoint},
        "pred": {"R_obj2cam": R_orig2cam.tolist(), "t_obj2cam": None if t_orig2cam is None else t_orig2cam.tolist(),
                 **extra},
        "errors": {
            "rot_deg": rot,
            "rot_plain_deg": rot_plain,
            "add": add if math.isfinite(add) else None,
            "add_metric": "ADD-S" if obj.symmetric else "ADD",
            "add_ok": bool(math.isfinite(add) and add < ev.ADD_DIAMETER_FRACTION * obj.diameter),
            "add_box": add_box if math.isfinite(add_box) else None,
            "t_err": ev.translation_error(t_orig2cam, inst.t_orig2cam),
        },
    }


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
    symmetry="auto",
) -> dict:
    """Evaluate ``predictor`` (a :class:`pfs_cli.evaluate.runner.EvalPredictor`, such as
    :class:`pfs_cli.predict.Predictor`) on a BOP split; returns the summary.

    * Each object mesh is loaded once (``up='z'``) and embedded once per predictor; instances are
      batched per object, ``images_per_batch`` images at a time; each image is read once.
    * ``random_shape``: a baseline where every instance gets the embedding of ANOTHER object's mesh
      (chosen at random with ``seed`` among the dataset's other models).
    * ``extra_predictors``: ``{name: predictor}`` evaluated on the same instances (e.g. a shape-less model).
    * ``out_dir``: write report.json, report.md, plots and a contact sheet there (:mod:`pfs_cli.evaluate.report`).
    * ``progress(stage, done, total)`` is called as work advances (stages: embed, predict, report).
    * ``symmetry``: ``"auto"`` (the dataset's symmetries where models_info.json gives them, else the ones
      detected in the mesh), ``"none"``, a path to a models_info-like JSON ``{obj_id: {symmetries_continuous,
      symmetries_discrete}}``, or ``{obj_id: Symmetries}``: the symmetry-aware rotation error and ADD-S use
      it, and the predictions (:func:`resolve_symmetries`); the summary says per object ``symmetry_source``.

    The summary's keys are documented in docs/EVAL.md (schema ``pfs-bop-eval-v1``); ``nan`` becomes None.
    """
    from ..mesh import load_mesh
    from .report import jsonable

    t_start = time.perf_counter()
    timing: dict = {}
    if isinstance(symmetry, (str, os.PathLike)) and str(symmetry) not in ("auto", "none"):
        from ..predict.symmetric import read_symmetry_file

        sym_mode, sym_label = read_symmetry_file(symmetry, per_object=True), f"file:{symmetry}"
    else:
        sym_mode, sym_label = symmetry, symmetry if isinstance(symmetry, str) else "given"
    detect = str(box) == DETECT_BOX  # boxes found from the mesh (pfs_cli.evaluate.bop_detect), scored against gt_visib
    ds = load_bop_dataset(dataset_dir, split=split, objects=objects, min_visib=min_visib,
                          box="gt_visib" if detect else box)
    insts = ds.instances
    timing["read_dataset_s"] = time.perf_counter() - t_start

    methods = [Method(method_name, predictor, {})]
    notes = []
    pool = sorted(o for o, ob in ds.objects.items() if ob.model_path.is_file())
    other = {}  # random_shape: instance index -> the object whose mesh it is given
    if random_shape:
        if len(pool) < 2:
            notes.append("random_shape skipped: it needs at least 2 object models")
        else:
            rng = np.random.default_rng(seed)
            for k, inst in enumerate(insts):
                choices = [o for o in pool if o != inst.obj_id]
                other[k] = int(choices[rng.integers(len(choices))])
            methods.append(Method("random_shape", predictor, {}, shape_of=lambda s: other[s.key]))
    for name, p in (extra_predictors or {}).items():
        if str(name) in {m.name for m in methods}:
            raise ValueError(f"extra predictor name {name!r} is already used")
        methods.append(Method(str(name), p, {}))
    wanted = {m.name: ds.eval_obj_ids if m.shape_of is None else sorted(set(other.values())) for m in methods}

    t0 = time.perf_counter()
    need = sorted({o for ids in wanted.values() for o in ids})
    meshes = {o: load_mesh(ds.objects[o].model_path, up="z") for o in need}
    points = {o: load_model_points(ds.objects[o]) for o in ds.eval_obj_ids}
    timing["load_meshes_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds.objects, detected = resolve_symmetries(ds.objects, meshes, sym_mode)
    timing["symmetry_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _embed_all(methods, meshes, wanted, progress)
    _set_embedding_symmetry(methods, ds.objects)
    timing["embed_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    gt_vp = [_gt_viewpoint(meshes[i.obj_id], i) for i in insts]
    metrics_s = time.perf_counter() - t0

    found = {}
    if detect:
        found = timed_locate(insts, predictor, methods[0].embeddings, meshes, timing,
                             (lambda done, total: progress("localise", done, total)) if progress else None)

    def score(sample: Sample, est, shape_obj_id) -> dict:
        inst = sample.truth
        if detect:  # the answer's confidence weighs the found box in, as predict's does
            localise_confidence(est, found[sample.key][0], getattr(predictor, "calibration", None))
        rec = _score(inst, ds.objects[inst.obj_id], points[inst.obj_id], est, sample.intrinsics, gt_vp[sample.key],
                     ds.root, shape_obj_id)
        return {**rec, "localisation": record_fields(found[sample.key])} if detect else rec

    timing["read_images_s"] = 0.0
    boxes = {k: f[0].bbox_xywh for k, f in found.items()}
    res = run(methods, _photo_batches(insts, images_per_batch, timing, boxes), score, top_k=1,
              progress=(lambda done: progress("predict", done, len(insts))) if progress else None)
    timing["predict_s"] = res.predict_seconds

    t0 = time.perf_counter()
    records = {m.name: [res.records[m.name][k] for k in range(len(insts))] for m in methods}
    method_summaries = {m.name: _summaries(records[m.name], ds.objects, ds.eval_obj_ids, detected) for m in methods}
    if detect:
        for m in methods:
            add_box_metrics(method_summaries[m.name], records[m.name], ds.eval_obj_ids)
    timing["metrics_s"] = metrics_s + res.score_seconds + time.perf_counter() - t0

    t_sources = sorted({r["pred"]["t_source"] for r in records[method_name] if r["pred"]["t_source"]})
    summary = {
        "schema": "pfs-bop-eval-v1",
        "dataset": str(ds.root),
        "split": ds.split,
        "method": method_name,
        "weights": predictor.weights_id,
        "tta": predictor.tta,
        "tta_passes": predictor.tta_passes,
        "refine_comparator_sha256": predictor.comparator_sha256 if predictor.refine else None,
        "refine": predictor.refine,
        "crop_context": predictor.config.crop_context,
        "filter": {"objects": ds.eval_obj_ids, "min_visib": ds.min_visib},
        "box_source": f"detect ({LOCALISER_ID}; IoU against gt_visib)" if detect else ds.box_source,
        "symmetry": sym_label,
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
            if m.shape_of is not None
            else "an extra predictor, same instances",
            "weights": m.predictor.weights_id,
            "tta": m.predictor.tta,
            "tta_passes": m.predictor.tta_passes,
            "refine": m.predictor.refine,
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
    main = records[method_name]
    files.update(write_confidence_figures(out_dir, summary, [_overall(r) for r in main],
                                          [r["errors"]["rot_deg"] for r in main]))
    timing["report_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start
    timing["per_instance_ms"] = 1000.0 * timing["total_s"] / len(insts)
    summary["timing"] = timing
    summary["out_dir"] = str(out_dir)
    summary["files"] = {**files, "report_json": str(Path(out_dir) / REPORT_JSON), "report_md": str(Path(out_dir) / REPORT_MD)}
    summary = jsonable(summary)
    write_report(out_dir, bop_report_doc(summary, records), markdown_report(summary))
    return summary

"""The fixed-seed synthetic test set (novel meshes, unseen backgrounds / textures) and its evaluation.

Build (once): :func:`build_synthetic_testset` renders the meshes of the ``novel`` split
(Sweet Home 3D Vehicles and Characters, 15% of the procedural and random_urdfs shapes) into
their own cache with ``texture_split='test'`` (procedural texture families never used in
training, the test share of the pybullet_data images), then composes a fixed set of query
crops (realism 2, ``background_split='test'``, box jitter; no flip, no shape shift, no extra
in-plane rotation) and stores them, so the set stays fixed even if the Dataset code changes::

    <out>/cache/...            the test meshes' cache (views for the model; pfs_cli.data.cache)
    <out>/testset.npz          images (N, H, W, 3) uint8, angles_deg (N, 3), item (N,), ids, categories
    <out>/testset.json         how it was made (seed, meshes, counts)

Evaluate: :func:`evaluate_synthetic` runs weights on it (a :class:`pfs_cli.predict.Predictor` through
the evaluation runner, :mod:`pfs_cli.evaluate.runner`) and writes ``report.json`` and
``report.md``: Acc_pi/6 (% of samples with geodesic rotation error < 30 deg) and MedErr (deg)
per category, their mean over categories, and over all samples.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..errors import PfsError
from ..io import write_npz_atomic, write_text_atomic

TESTSET_VERSION = 1


class SyntheticTestsetError(PfsError):
    """A synthetic test set that is missing or does not fit the weights; the message says the fix."""


def build_synthetic_testset(manifests, out_dir: str | os.PathLike, queries_per_mesh: int = 4,
                            samples_per_query: int = 1,
                            image_size_px: int = 128, view_size_px: int = 64, seed: int = 1234,
                            max_meshes: int | None = None, workers: int = 2, splits=("novel",),
                            progress: bool | None = None, view_elevations_deg=(0.0, 30.0),
                            distance_radii: tuple[float, float] | None = None) -> dict:
    """Render and compose the fixed synthetic test set from the ``splits`` meshes of ``manifests``.

    ``distance_radii``: the range of query camera distances in bounding-sphere radii (default: the
    training cache's, ``CacheConfig.distance``); a far range (say 8-20) shows the objects with the weak
    perspective of most real photos."""
    from pfs_cli.model import ModelConfig

    from ..data.cache import CacheConfig
    from ..data.cache_build import build_cache
    from ..data.corpora import Manifest, load_manifests, write_manifest
    from ..data.dataset import AugmentConfig, SampleDataset, cache_items

    out = Path(out_dir)
    entries = [e for e in load_manifests(manifests) if e.split in splits]
    if not entries:
        raise SyntheticTestsetError(f"no meshes in splits {list(splits)} of {list(map(str, manifests))}")
    if max_meshes:
        rng = np.random.default_rng(seed)  # a fixed, category-mixed subset
        entries = [entries[i] for i in sorted(rng.permutation(len(entries))[:max_meshes])]
    man = write_manifest(Manifest("synthetic-test", entries, seed=seed), out / "testset_manifest.json")
    extra = {"distance": tuple(distance_radii)} if distance_radii is not None else {}
    cc = CacheConfig(view_size_px=view_size_px, n_queries=queries_per_mesh, texture_split="test", seed=seed,
                     view_elevations_deg=tuple(view_elevations_deg), **extra)
    rep = build_cache([man], out / "cache", cc, workers=workers, splits=splits, progress=progress)
    items = cache_items(out / "cache", [man], splits)
    if not items:
        raise SyntheticTestsetError(f"none of the {len(entries)} test meshes rendered: {rep.failed[:3]}")
    mc = ModelConfig(encoder="none", image_size_px=image_size_px, view_size_px=view_size_px)
    aug = AugmentConfig(realism=2.0, azimuth_shift_deg=0.0, flip_prob=0.0, inplane_rot_deg=0.0,
                        background_split="test")
    ds = SampleDataset(items, mc, aug, seed=seed, cache_config=cc)
    images, angles, item_idx = [], [], []
    for i in range(len(items)):
        for j in range(queries_per_mesh):
            for r in range(samples_per_query):
                rng = np.random.default_rng([seed, i, j, r])
                p = {"item": i, "query": j, "shift_steps": 0, "flip": False, "rot_deg": 0.0, "level": 2}
                s = ds.compose(p, rng)
                images.append((s["image"].transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8))
                angles.append(s["angles_deg"])
                item_idx.append(i)
    ids = np.array([it.id for it in items])
    cats = np.array([it.category for it in items])
    write_npz_atomic(out / "testset.npz", {"images": np.stack(images), "angles_deg": np.stack(angles).astype(np.float32),
                                           "item": np.array(item_idx, np.int64), "ids": ids, "categories": cats})
    info = {"version": TESTSET_VERSION, "seed": seed, "n_samples": len(images), "n_meshes": len(items),
            "image_size_px": image_size_px, "view_size_px": view_size_px, "queries_per_mesh": queries_per_mesh,
            "distance_radii": list(cc.distance),
            "categories": {c: int((cats[np.array(item_idx)] == c).sum()) for c in sorted(set(cats))},
            "failed": rep.failed, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_text_atomic(out / "testset.json", json.dumps(info, indent=1))
    return info


def _default_distance() -> tuple[float, float]:
    from ..data.cache import CacheConfig

    return CacheConfig().distance


def _load_testset(testset_dir: Path):
    p = testset_dir / "testset.npz"
    if not p.exists():
        raise SyntheticTestsetError(f"{testset_dir}: no testset.npz; build it first (`pfs data build-testset`)")
    z = np.load(p, allow_pickle=False)
    return {k: z[k] for k in z.files}


def evaluate_synthetic(weights, testset_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                       batch_size: int = 32, device: str = "cpu", bf16: bool = False, limit: int | None = None,
                       random_shape: bool = False, tta: bool | int | list | tuple = False, refine: bool = False,
                       symmetry="none") -> dict:
    """Run ``weights`` (a name, a path, or a PoseNet) on the test set; write report.json / report.md.

    The samples are the set's query crops, already at the crop size (resized to the weights' input size
    if it differs), predicted by a :class:`pfs_cli.predict.Predictor` (:meth:`~pfs_cli.predict.Predictor.predict_crops`,
    ``batch_size`` crops per forward pass) with each mesh's embedding made from the views cached with
    the set (:meth:`~pfs_cli.predict.Predictor.embed_inputs`; the points for encoder 'pc'), not re-rendered.

    ``random_shape``: give every sample the shape of ANOTHER test mesh (a fixed derangement of the
    meshes, seed 0): the gap to the true-shape result is what the shape input adds.
    ``tta``: True averages over the default passes' shape shifts and mirrors
    (:func:`pfs_cli.tta.default_tta_passes`: 4 with the refinement, else 8; encoder 'mv' only, ignored for the
    others, and the report's ``tta`` says which was done), a pass count (:func:`pfs_cli.tta.tta_transforms`), or
    an explicit list of ``(shift_deg, flip)`` transforms (``tta_transforms`` in the report).
    ``refine``: render-and-compare refinement of each viewpoint (:mod:`pfs_cli.predict.refine`) with the
    sample's mesh (the other mesh with ``random_shape``), for models that have the match encoder;
    the report's ``refine`` says whether it ran. Without a box or intrinsics, its camera distance is
    the refinement's default.
    ``symmetry`` (issue 30): ``"none"`` (the plain geodesic error, predictions without symmetry), ``"auto"`` (each
    mesh's symmetry detected, :func:`pfs_cli.symmetry.detect_symmetries`), or ``{mesh id: Symmetries}`` (a FILE's;
    meshes absent from it have none): the predictions use the shape's symmetry (one canonical member, the
    quotient search: :mod:`pfs_cli.predict.symmetric`) and the error is the smallest over the sample's mesh's
    symmetric copies of the truth (:func:`pfs_cli.evaluate.metrics.symmetric_rotation_error_deg`); each sample's
    record says its mesh's ``symmetry_kind`` and its ``plain_err_deg``, and the report ``symmetry`` the mode and
    how many meshes were symmetric.

    Returns the report dict: ``overall`` {acc_pi6, median_err_deg, n}, ``per_category``
    {cat: {...}}, ``mean_over_categories`` {acc_pi6, median_err_deg}, weights id, test set info,
    and ``samples``: per sample its mesh, category, true and predicted angles and error.
    """
    import torch

    from ..data.cache import load_cache_config
    from ..pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation
    from ..predict.predictor import Predictor
    from .confidence import confidence_metrics, write_confidence_figures
    from .metrics import acc_pi6, median_error, symmetric_rotation_error_deg
    from .runner import Method, Sample, run

    tdir = Path(testset_dir)
    ts = _load_testset(tdir)
    info = json.loads((tdir / "testset.json").read_text())
    predictor = Predictor(weights, device=device, bf16=bf16, batch_size=batch_size, refine=refine,
                          tta=tta, fast=False)
    wid = {k: predictor.weights_id[k] for k in ("name", "sha256")}
    mc = predictor.config
    cc = load_cache_config(tdir / "cache")
    if mc.encoder == "mv" and mc.view_size_px != cc.view_size_px:
        raise SyntheticTestsetError(f"the weights want {mc.view_size_px} px views, the test set has {cc.view_size_px}: "
                           f"rebuild it with view_size_px={mc.view_size_px}")
    missing = sorted(set(mc.view_elevations_deg) - set(cc.view_elevations_deg)) if mc.encoder == "mv" else []
    if missing:
        raise SyntheticTestsetError(
            f"the weights want views at elevations {missing} deg, the test set has {list(cc.view_elevations_deg)}: add "
            f"them with `pfs data rerender-views {tdir / 'cache'} --manifest {tdir / 'testset_manifest.json'} "
            f"--view-elevations={','.join(f'{e:g}' for e in sorted(set(cc.view_elevations_deg) | set(missing)))}`")
    n = len(ts["images"]) if not limit else min(limit, len(ts["images"]))
    items = sorted({int(v) for v in ts["item"]})
    shape_of = {it: it for it in items}
    if random_shape and len(items) > 1:
        shift = int(np.random.default_rng(0).integers(1, len(items)))
        shape_of = {it: items[(k + shift) % len(items)] for k, it in enumerate(items)}
    if predictor.refine or symmetry != "none":
        entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
    embeddings: dict = {}  # mesh index -> its embedding (with refinement, it holds the mesh: those of one batch)
    symmetries: dict = {}  # mesh index -> (its symmetry meta or None, the metric's pairs in the norm frame)

    def load(it: int):
        from ..mesh import load_mesh

        e = entries[str(ts["ids"][it])]
        return load_mesh(e["path"], up=e["up"])

    def symmetry_of(it: int, mesh=None):
        if it not in symmetries:
            symmetries[it] = _mesh_symmetry(symmetry, str(ts["ids"][it]), mesh if mesh is not None else
                                            (load(it) if symmetry != "none" else None))
        return symmetries[it]

    def embedding(it: int):
        if it not in embeddings:
            # the mesh: for the refinement, and for a symmetry (its meta is in the mesh's original frame)
            mesh = load(it) if predictor.refine or symmetry != "none" else None
            sym_meta = symmetry_of(it, mesh)[0]
            if mc.encoder == "none":
                embeddings[it] = predictor.embed_inputs(mesh)
            else:
                with np.load(tdir / "cache" / "samples" / f"{ts['ids'][it]}.npz", allow_pickle=False) as z:
                    if mc.encoder == "mv":
                        embeddings[it] = predictor.embed_inputs(mesh, view_grid=z["views"],
                                                                view_az_step_deg=cc.view_az_step_deg,
                                                                view_elevations_deg=cc.view_elevations_deg)
                    else:
                        pts = z["points"].astype(np.float32)
                        sel = np.random.default_rng(it).choice(len(pts), mc.n_points, replace=len(pts) < mc.n_points)
                        embeddings[it] = predictor.embed_inputs(mesh, points=pts[sel])
            if sym_meta is not None:  # the predictions report one canonical member and search the quotient
                embeddings[it].meta["symmetry"] = sym_meta
            if not predictor.refine:  # its normalisation is in the meta; the mesh is not kept
                embeddings[it].mesh = None
        return embeddings[it]

    def batches():
        for s in range(0, n, batch_size):
            idx = list(range(s, min(n, s + batch_size)))
            imgs = torch.as_tensor(ts["images"][idx].transpose(0, 3, 1, 2).astype(np.float32) / 255.0).to(device)
            if mc.image_size_px != imgs.shape[-1]:
                imgs = torch.nn.functional.interpolate(imgs, size=(mc.image_size_px,) * 2, mode="bilinear",
                                                       antialias=True, align_corners=False)
            if predictor.refine:  # let go of the meshes no longer needed (samples come in mesh order)
                needed = {shape_of[int(ts["item"][i])] for i in idx}
                for it in [k for k in embeddings if k not in needed]:
                    predictor.renderer.forget(embeddings.pop(it).mesh)
            yield [Sample(i, imgs[j], None, ts["angles_deg"][i], int(ts["item"][i])) for j, i in enumerate(idx)]

    def score(sample: Sample, est, _shape) -> dict:
        vp, r = est.viewpoint, est.refinement
        pred = [float(vp.azimuth_deg), float(vp.elevation_deg), float(vp.inplane_deg)]
        network = pred if r is None else [float(r["network_viewpoint"][k]) for k in ("azimuth", "elevation", "inplane")]
        R_pred = viewpoint_to_rotation(Viewpoint(*pred))
        R_true = viewpoint_to_rotation(Viewpoint(*(float(x) for x in sample.truth)))
        sym_meta, pairs = symmetry_of(sample.shape)  # the sample's own mesh's (also with random_shape)
        plain = geodesic_error_deg(R_pred, R_true)
        err = symmetric_rotation_error_deg(R_pred, R_true, pairs) if pairs else plain
        return {"pred_deg": pred, "network_pred_deg": network, "refine_start": None if r is None else r["start"],
                "err_deg": float(err), "plain_err_deg": float(plain),
                "symmetry_kind": "none" if sym_meta is None else sym_meta["kind"], "confidence": dict(est.confidence),
                "confidence_features": est.confidence_features}

    t0 = time.perf_counter()
    method = Method("pfs", predictor, embedding, shape_of=lambda s: shape_of[s.shape])
    res = run([method], batches(), score, top_k=1)
    recs = [res.records["pfs"][i] for i in range(n)]
    errs = np.asarray([r["err_deg"] for r in recs])
    conf = [r["confidence"].get("overall") for r in recs]
    cats = ts["categories"][ts["item"][:n]]
    per = {}
    for c in sorted(set(cats)):
        e = errs[cats == c]
        per[str(c)] = {"acc_pi6": acc_pi6(e), "median_err_deg": median_error(e), "n": int(len(e))}
    report = {
        "weights": wid,
        "random_shape": bool(random_shape),
        # the symmetry mode, and the meshes whose symmetry the predictions and the error used
        "symmetry": {"mode": symmetry if isinstance(symmetry, str) else "file",
                     "symmetric_meshes": sorted(str(ts["ids"][it]) for it, (m, _) in symmetries.items() if m)},
        "tta": predictor.tta,
        "tta_transforms": [list(t) for t in predictor.transforms],
        "refine": predictor.refine,
        # the refinement's polish comparator (its sha256), or None: the match features alone
        "refine_comparator_sha256": predictor.comparator_sha256 if predictor.refine else None,
        "model_config": mc.to_dict(),
        "testset": {"dir": str(tdir), **{k: info[k] for k in ("seed", "n_samples", "n_meshes", "created")},
                    # sets built before the field existed used the default (a light import: no GL)
                    "distance_radii": info.get("distance_radii", list(_default_distance()))},
        "overall": {"acc_pi6": acc_pi6(errs), "median_err_deg": median_error(errs), "n": int(len(errs)),
                    **confidence_metrics(conf, errs)},
        "per_category": per,
        "mean_over_categories": {"acc_pi6": float(np.mean([v["acc_pi6"] for v in per.values()])),
                                 "median_err_deg": float(np.mean([v["median_err_deg"] for v in per.values()]))},
        "seconds": time.perf_counter() - t0,
        # One record per sample, in test-set order: what was predicted against the truth (degrees).
        "samples": [{"index": i, "mesh": str(ts["ids"][int(ts["item"][i])]), "category": str(cats[i]),
                     "true_deg": [float(x) for x in ts["angles_deg"][i]], **recs[i]} for i in range(n)],
    }
    if out_dir is not None:
        from .report import write_report

        report["files"] = write_confidence_figures(out_dir, report["overall"], conf, errs)
        write_report(out_dir, report, synthetic_report_markdown(report))
    return report


def _mesh_symmetry(mode, mesh_id: str, mesh) -> tuple[dict | None, tuple]:
    """A test mesh's symmetry under an :func:`evaluate_synthetic` ``symmetry`` mode: (its embedding's ``symmetry``
    meta, or None when it has none; the metric's (R, t) pairs in the norm frame, the frame of the set's angles)."""
    from ..symmetry import detect_symmetries, symmetry_meta
    from .bop_format import symmetry_pairs

    if mode == "none" or mesh is None:
        return None, ()
    sym, source = (detect_symmetries(mesh), "detected") if mode == "auto" else (mode.get(mesh_id), "file")
    if sym is None or not sym.is_symmetric:
        return None, ()
    Ru = np.asarray(mesh.R_orig2canon, dtype=np.float64)  # a member R of the original frame is Ru R Ru^T here
    return symmetry_meta(sym, source), tuple((Ru @ R @ Ru.T, t) for R, t in symmetry_pairs(sym))


def synthetic_report_markdown(report: dict) -> str:
    """report.md of a synthetic test-set evaluation: Acc_pi/6 and MedErr per category."""
    lines = [
        "# Synthetic novel-object test set",
        "",
        f"Weights: `{report['weights']['name']}` (sha256 {str(report['weights']['sha256'])[:12]}), "
        f"encoder {report['model_config']['encoder']}. Test set: {report['testset']['n_samples']} samples of "
        f"{report['testset']['n_meshes']} held-out meshes (seed {report['testset']['seed']}). Symmetry: "
        f"{report['symmetry']['mode']} ({len(report['symmetry']['symmetric_meshes'])} meshes symmetric: their "
        "predictions and errors use it).",
        "",
        "| category | n | Acc_pi/6 (%) | MedErr (deg) |",
        "|---|---|---|---|",
    ]
    for c, v in report["per_category"].items():
        lines.append(f"| {c} | {v['n']} | {v['acc_pi6']:.1f} | {v['median_err_deg']:.1f} |")
    m, o = report["mean_over_categories"], report["overall"]
    lines.append(f"| **mean over categories** | | **{m['acc_pi6']:.1f}** | **{m['median_err_deg']:.1f}** |")
    lines.append(f"| all samples | {o['n']} | {o['acc_pi6']:.1f} | {o['median_err_deg']:.1f} |")
    from .confidence import confidence_markdown

    lines += confidence_markdown(o)
    figs = [v for v in (report.get("files") or {}).values() if v]
    lines += ["", " ".join(f"![{Path(v).stem}]({Path(v).name})" for v in figs)] if figs else []
    return "\n".join(lines) + "\n"

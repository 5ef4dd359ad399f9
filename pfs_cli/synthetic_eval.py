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

Evaluate: :func:`evaluate_synthetic` runs weights on it and writes ``report.json`` and
``report.md``: Acc_pi/6 (% of samples with geodesic rotation error < 30 deg) and MedErr (deg)
per category, their mean over categories, and over all samples.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .errors import PfsError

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

    from .data.cache import CacheConfig, build_cache
    from .data.corpora import Manifest, load_manifests, write_manifest
    from .data.dataset import AugmentConfig, SampleDataset, cache_items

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
    tmp = out / f".testset.npz.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, images=np.stack(images), angles_deg=np.stack(angles).astype(np.float32),
                            item=np.array(item_idx, np.int64), ids=ids, categories=cats)
    os.replace(tmp, out / "testset.npz")
    info = {"version": TESTSET_VERSION, "seed": seed, "n_samples": len(images), "n_meshes": len(items),
            "image_size_px": image_size_px, "view_size_px": view_size_px, "queries_per_mesh": queries_per_mesh,
            "distance_radii": list(cc.distance),
            "categories": {c: int((cats[np.array(item_idx)] == c).sum()) for c in sorted(set(cats))},
            "failed": rep.failed, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (out / "testset.json").write_text(json.dumps(info, indent=1))
    return info


def _default_distance() -> tuple[float, float]:
    from .data.cache import CacheConfig

    return CacheConfig().distance


def _load_testset(testset_dir: Path):
    p = testset_dir / "testset.npz"
    if not p.exists():
        raise SyntheticTestsetError(f"{testset_dir}: no testset.npz; build it first (`pfs eval synthetic --build`)")
    z = np.load(p, allow_pickle=False)
    return {k: z[k] for k in z.files}


def evaluate_synthetic(weights, testset_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                       batch_size: int = 32, device: str = "cpu", bf16: bool = False, limit: int | None = None,
                       random_shape: bool = False, tta: bool = False, refine: bool = False) -> dict:
    """Run ``weights`` (a name, a path, or a PoseNet) on the test set; write report.json / report.md.

    ``random_shape``: give every sample the shape of ANOTHER test mesh (a fixed derangement of the
    meshes, seed 0): the gap to the true-shape result is what the shape input adds.
    ``tta``: average over the shape shifts and mirrors of
    :data:`pfs_cli.model.decode.TTA_TRANSFORMS` (8 forward passes per sample; encoder 'mv'
    only, ignored for the others, and the report's ``tta`` says which was done), or over an
    explicit list of ``(shift_deg, flip)`` transforms (``tta_transforms`` in the report).
    ``refine``: render-and-compare refinement of each viewpoint (:mod:`pfs_cli.refine`) with the
    sample's mesh (the other mesh with ``random_shape``), for models that have the match encoder;
    the report's ``refine`` says whether it ran.

    Returns the report dict: ``overall`` {acc_pi6, median_err_deg, n}, ``per_category``
    {cat: {...}}, ``mean_over_categories`` {acc_pi6, median_err_deg}, weights id, test set info,
    and ``samples``: per sample its mesh, category, true and predicted angles and error.
    """
    import torch

    from pfs_cli.evaluate import acc_pi6, median_error
    from pfs_cli.model import PoseNet, autocast_context, decode_viewpoints
    from pfs_cli.model.decode import TTA_TRANSFORMS
    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

    from .data.cache import load_cache_config
    from .views import select_views
    from .refine import ALTERNATIVES_CONSIDERED, Refiner, can_refine

    tdir = Path(testset_dir)
    ts = _load_testset(tdir)
    info = json.loads((tdir / "testset.json").read_text())
    comparator = None
    if isinstance(weights, PoseNet):
        model, wid = weights, {"name": "in-memory model", "sha256": None}
    else:
        from pfs_cli.weights import load_weights

        lw = load_weights(weights, device=device)
        model, wid, comparator = lw.model, lw.id.as_dict(), lw.comparator
    model = model.to(device).eval()
    mc = model.config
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

    if isinstance(tta, (list, tuple)):  # an explicit set of (shift_deg, flip) transforms
        transforms = tuple((float(sh), bool(fl)) for sh, fl in tta) or ((0.0, False),)
    else:
        transforms = TTA_TRANSFORMS if tta else ((0.0, False),)
    if mc.encoder != "mv":  # the shape transforms act on views
        transforms = ((0.0, False),)
    tta = len(transforms) > 1

    features: dict[tuple, torch.Tensor] = {}  # (mesh, shift, flip) -> shape feature: each encoded once

    def shape_feature(it: int, shift_deg: float, flip: bool):
        key = (it, shift_deg, flip)
        if key not in features:
            path = tdir / "cache" / "samples" / f"{ts['ids'][it]}.npz"
            with np.load(path, allow_pickle=False) as z:
                if mc.encoder == "mv":
                    v = select_views(z["views"], cc.view_az_step_deg, cc.view_elevations_deg, mc.view_azimuths_deg,
                                     mc.view_elevations_deg, int(round(shift_deg / cc.view_az_step_deg)), flip)
                    x = np.repeat(v[:, None], 3, axis=1).astype(np.float32) / 255.0
                else:
                    pts = z["points"].astype(np.float32)
                    sel = np.random.default_rng(it).choice(len(pts), mc.n_points, replace=len(pts) < mc.n_points)
                    x = np.ascontiguousarray(pts[sel].T)
            with autocast_context(device, bf16):
                features[key] = model.encode_shape(torch.as_tensor(x)[None].to(device))[0]
        return features[key]

    def shape_input(idx, shift_deg=0.0, flip=False):
        if mc.encoder == "none":
            return None
        return torch.stack([shape_feature(shape_of[int(ts["item"][i])], shift_deg, flip) for i in idx])

    refiner, meshes = None, {}
    if refine and can_refine(mc):
        from .render import Renderer

        refiner = Refiner(model, Renderer(), device=device, autocast=lambda: autocast_context(device, bf16),
                          comparator=comparator)
        entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}

    def mesh_of(it: int):
        from .mesh import load_mesh

        if it not in meshes:
            e = entries[str(ts["ids"][it])]
            meshes.clear()  # samples come in mesh order: keep one
            refiner.renderer.close()
            meshes[it] = load_mesh(e["path"], up=e["up"])
        return meshes[it]

    errs, preds, network_preds, starts = [], [], [], []
    t0 = time.perf_counter()
    with torch.no_grad():
        for s in range(0, n, batch_size):
            idx = list(range(s, min(n, s + batch_size)))
            imgs = torch.as_tensor(ts["images"][idx].transpose(0, 3, 1, 2).astype(np.float32) / 255.0).to(device)
            if mc.image_size_px != imgs.shape[-1]:
                imgs = torch.nn.functional.interpolate(imgs, size=(mc.image_size_px,) * 2, mode="bilinear",
                                                       antialias=True, align_corners=False)
            with autocast_context(device, bf16):
                out = model.forward_tta(imgs, [shape_input(idx, sh, fl) for sh, fl in transforms], transforms)
            dec = decode_viewpoints(out, mc, top_k=ALTERNATIVES_CONSIDERED if refiner is not None else 1)
            for j, (pred, gt) in enumerate(zip(dec.angles_deg, ts["angles_deg"][idx])):
                network_preds.append([float(x) for x in pred])
                if refiner is not None:
                    r = refiner.refine_decoded(mesh_of(shape_of[int(ts["item"][idx[j]])]), imgs[j].float().cpu(), dec, j)
                    starts.append(r.start)
                    v = r.viewpoint
                    pred = (v.azimuth_deg, v.elevation_deg, v.inplane_deg)
                preds.append([float(x) for x in pred])
                errs.append(geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*pred)),
                                               viewpoint_to_rotation(Viewpoint(*(float(x) for x in gt)))))
    errs = np.asarray(errs)
    cats = ts["categories"][ts["item"][:n]]
    per = {}
    for c in sorted(set(cats)):
        e = errs[cats == c]
        per[str(c)] = {"acc_pi6": acc_pi6(e), "median_err_deg": median_error(e), "n": int(len(e))}
    report = {
        "weights": wid,
        "random_shape": bool(random_shape),
        "tta": bool(tta),
        "tta_transforms": [list(t) for t in transforms],
        "refine": refiner is not None,
        # the refinement's polish comparator (its sha256), or None: the match features alone
        "refine_comparator_sha256": lw.comparator_sha256 if refiner is not None and comparator is not None else None,
        "model_config": mc.to_dict(),
        "testset": {"dir": str(tdir), **{k: info[k] for k in ("seed", "n_samples", "n_meshes", "created")},
                    # sets built before the field existed used the default (a light import: no GL)
                    "distance_radii": info.get("distance_radii", list(_default_distance()))},
        "overall": {"acc_pi6": acc_pi6(errs), "median_err_deg": median_error(errs), "n": int(len(errs))},
        "per_category": per,
        "mean_over_categories": {"acc_pi6": float(np.mean([v["acc_pi6"] for v in per.values()])),
                                 "median_err_deg": float(np.mean([v["median_err_deg"] for v in per.values()]))},
        "seconds": time.perf_counter() - t0,
        # One record per sample, in test-set order: what was predicted against the truth (degrees).
        "samples": [{"index": i, "mesh": str(ts["ids"][int(ts["item"][i])]), "category": str(cats[i]),
                     "true_deg": [float(x) for x in ts["angles_deg"][i]], "pred_deg": preds[i],
                     "network_pred_deg": network_preds[i], "refine_start": starts[i] if starts else None,
                     "err_deg": float(errs[i])} for i in range(n)],
    }
    if out_dir is not None:
        from .report import write_report

        write_report(out_dir, report, synthetic_report_markdown(report))
    return report


def synthetic_report_markdown(report: dict) -> str:
    """report.md of a synthetic test-set evaluation: Acc_pi/6 and MedErr per category."""
    lines = [
        "# Synthetic novel-object test set",
        "",
        f"Weights: `{report['weights']['name']}` (sha256 {str(report['weights']['sha256'])[:12]}), "
        f"encoder {report['model_config']['encoder']}. Test set: {report['testset']['n_samples']} samples of "
        f"{report['testset']['n_meshes']} held-out meshes (seed {report['testset']['seed']}).",
        "",
        "| category | n | Acc_pi/6 (%) | MedErr (deg) |",
        "|---|---|---|---|",
    ]
    for c, v in report["per_category"].items():
        lines.append(f"| {c} | {v['n']} | {v['acc_pi6']:.1f} | {v['median_err_deg']:.1f} |")
    m, o = report["mean_over_categories"], report["overall"]
    lines.append(f"| **mean over categories** | | **{m['acc_pi6']:.1f}** | **{m['median_err_deg']:.1f}** |")
    lines.append(f"| all samples | {o['n']} | {o['acc_pi6']:.1f} | {o['median_err_deg']:.1f} |")
    return "\n".join(lines) + "\n"

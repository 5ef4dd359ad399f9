"""Write benchmarks/accuracy.md from the outputs of benchmarks/run_accuracy.sh.

    python benchmarks/make_accuracy_md.py OUT_DIR      # OUT_DIR as given to run_accuracy.sh
    python benchmarks/make_accuracy_md.py OUT_DIR --earlier DIR   # rows OUT_DIR lacks, from an earlier run

``--earlier``: a folder of an earlier run's summaries (a copy of ``benchmarks/results/accuracy``) for the
rows whose weights are not at hand: the files OUT_DIR lacks are taken from it, and the Baseline of its
lmo-dev run when OUT_DIR's lmo-dev run has none. accuracy.md names each row taken so.

Copies the small summaries into benchmarks/results/accuracy/ (never the photos or crops of the
benchmark data) and writes the tables from them: nothing in accuracy.md is typed by hand, but for the sections
of benchmarks/sections/ (measured by commands they name), copied in verbatim.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results" / "accuracy"

PAPER_LINEMOD_ADD = {"1": 7.5, "6": 15.4, "8": 18.6, "10": 100.0}  # ADD-0.1d without refinement (paper)
NAMES = {"1": "ape", "6": "cat", "8": "driller", "10": "eggbox"}
# The training stages of the shipped model, in turn (docs/TRAINING.md; each starts from the one before).
STAGE_CONFIGS = ("match_pretrain.json", "mv_default.json", "mv_effnet.json", "mv_wide.json", "mv_lowres.json",
                 "mv_lowres_more.json")


def f(v, nd=1):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def describe_tta(report: dict) -> str:
    tr = report.get("tta_transforms") or [[0.0, False]]
    shifts = sorted({float(t[0]) for t in tr})
    mirror = any(bool(t[1]) for t in tr)
    return (f"{len(tr)} passes over the shape azimuth shifts {'/'.join(f'{v:g}' for v in shifts)} deg"
            + (", each with and without a mirror" if mirror else "") + ", averaged")


def by_elevation_table(syn_mv: dict, lmo_report: Path) -> list[str]:
    """Acc_pi/6 per true-elevation band on both sets, when the per-sample records are there."""
    if "samples" not in syn_mv or not lmo_report.exists():
        return []
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from error_by_elevation import table_lines

    return table_lines({"novel": syn_mv, "lmo-dev": json.loads(lmo_report.read_text())})


def section_lines() -> list[str]:
    """benchmarks/sections/*.md verbatim, in name order: results measured by runs this script does not read (each
    section names its commands), kept in their own files so that regenerating accuracy.md keeps them."""
    L = []
    for p in sorted((ROOT / "benchmarks" / "sections").glob("*.md")):
        L += p.read_text().rstrip("\n").split("\n") + [""]
    return L


def confidence_lines(syn: dict, lmo: dict, syn_no_ref: dict | None, lmo_no_ref: dict | None) -> list[str]:
    """The confidence section (issue 31): how well confidence.overall ranks and how well it is calibrated, on the
    test sets, from the runs' own summaries (none when the runs predate it)."""
    rows = [("novel, refined", syn["mv"].get("overall", {})), ("far novel, refined", syn.get("mv-far", {}).get("overall", {})),
            ("lmo-dev, refined", lmo), ("novel, --no-refine", (syn_no_ref or {}).get("overall", {})),
            ("lmo-dev, --no-refine", lmo_no_ref or {})]
    rows = [(n, r) for n, r in rows if r.get("confidence_n")]
    if not rows:
        return []
    L = ["## Confidence (`confidence.overall`)", "",
         "Each answer's calibrated probability that its rotation error is below 30 deg (docs/OUTPUT.md), fitted on "
         "the validation sets only (`python benchmarks/fit_confidence.py VALSET_W/report.json VALSET_W2/report.json "
         "--write`, benchmarks/trials.md session 20) and reported here on the test sets once. AUROC: hits against "
         "misses; ECE: expected calibration error over 10 bins; accuracy of the most confident 50% and 80%.", "",
         "| run | n | Acc_pi/6 (%) | mean confidence | AUROC | ECE | Acc of top 50% | Acc of top 80% |",
         "|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        cov = r.get("acc_pi6_at_coverage") or {}
        L.append(f"| {name} | {r['confidence_n']} | {f(r.get('acc_pi6'))} | {f(r.get('mean_confidence'), 3)} | "
                 f"{f(r.get('confidence_auroc'), 3)} | {f(r.get('ece'), 3)} | {f(cov.get('50'))} | {f(cov.get('80'))} |")
    per = [(o, v) for o, v in (lmo.get("per_object") or {}).items() if v.get("confidence_auroc") is not None]
    if per:
        L += ["", "lmo-dev per object (refined): " + "; ".join(
            f"{o} {NAMES.get(o, '')}: AUROC {f(v['confidence_auroc'], 3)}, ECE {f(v.get('ece'), 3)}" for o, v in per) + "."]
    return L + [""]


def symmetry_lines(syn: dict) -> list[str]:
    """The synthetic rows with each mesh's detected symmetry (SYM= of run_accuracy.sh), against the plain rows."""
    if "mv-symmetry" not in syn:
        return []
    out = []
    for key, plain, label in (("mv-symmetry", "mv", "the set above"), ("mv-far-symmetry", "mv-far", "seen from far")):
        if key not in syn or plain not in syn:
            continue
        r, p = syn[key], syn[plain]
        n_sym = len(r["symmetry"]["symmetric_meshes"])
        per = ", ".join(f"{c} {f(p['per_category'][c]['acc_pi6'])} -> {f(r['per_category'][c]['acc_pi6'])}"
                        for c in r["per_category"] if c in p["per_category"])
        out.append(f"- {label}: {n_sym} of {r['testset']['n_meshes']} meshes detected symmetric; Ours (MV) "
                   f"{f(p['overall']['acc_pi6'])}% / {f(p['overall']['median_err_deg'])} deg -> "
                   f"**{f(r['overall']['acc_pi6'])}% / {f(r['overall']['median_err_deg'])} deg** (Acc_pi/6 per "
                   f"category: {per})")
    kinds = sorted({s["symmetry_kind"] for s in syn["mv-symmetry"]["samples"]} - {"none"})
    return ["", "With each mesh's detected symmetry (`--symmetry auto`, the default of `pfs eval synthetic` since "
            "session 23; `SYM=1` of run_accuracy.sh; the rows above use `--symmetry none`, the plain error): the "
            "symmetric meshes' predictions use the symmetry and their error is the smallest over the truth's "
            f"symmetric copies (docs/EVAL.md; kinds found: {', '.join(kinds) or 'none'}):", "", *out]


def _weights_pair(report: dict) -> tuple:
    """(network sha256, refinement comparator sha256) of an eval report; a predict record has no comparator
    field, so its second item is None."""
    return (report.get("weights") or {}).get("sha256"), report.get("refine_comparator_sha256")


def _reuse_refined(src: Path, earlier: Path) -> list[str]:
    """Refined rows OUT_DIR lacks (a run of lmo-dev alone), from the earlier run when that run used the same
    network and comparator as OUT_DIR's lmo-dev.json (checked by sha256); returns the names taken."""
    lmo = src / "lmo-dev.json"
    if not lmo.exists():
        return []
    want = _weights_pair(json.loads(lmo.read_text()))
    taken = []
    for name in ["synthetic-mv.json", "synthetic-mv-far.json", "synthetic-mv-symmetry.json",
                 "synthetic-mv-far-symmetry.json"] + [f"horse_{i:02d}.json" for i in range(4)]:
        e = earlier / name
        if (src / name).exists() or not e.exists():
            continue
        got = _weights_pair(json.loads(e.read_text()))
        if got[0] != want[0] or (name.startswith("synthetic") and got[1] != want[1]):
            raise SystemExit(f"{e}: other weights than {lmo} ({got} vs {want}); re-run it instead of reusing it")
        shutil.copy(e, src / name)
        taken.append(name)
    return taken


def main(out_dir: str, earlier: str | None = None) -> None:
    src = Path(out_dir)
    RES.mkdir(parents=True, exist_ok=True)
    reused, reused_refined = [], []  # files taken from the earlier run
    if earlier:
        # rows that do not refine (Baseline, PC, the model with --no-refine): what a run of the refined rows
        # only (ONLY=refined of run_accuracy.sh) leaves to the earlier run
        for name in ("synthetic-baseline.json", "synthetic-pc.json", "synthetic-mv-no-refine.json",
                     "synthetic-mv-no-tta.json", "synthetic-mv-random-shape.json", "synthetic-mv-bf16.json",
                     "synthetic-mv-far-no-refine.json", "lmo-dev-no-refine.json", "lmo-time-no-refine.txt",
                     "lmo-dev-baseline.json"):
            if not (src / name).exists() and (Path(earlier) / name).exists():
                shutil.copy(Path(earlier) / name, src / name)
                reused.append(name)
        reused_refined = _reuse_refined(src, Path(earlier))
    for name in ("synthetic-mv.json", "synthetic-mv-random-shape.json", "synthetic-mv-bf16.json",
                 "synthetic-baseline.json", "lmo-dev.json", "lmo-time.txt", "synthetic-mv-no-tta.json",
                 "synthetic-mv-no-refine.json", "lmo-dev-no-refine.json", "lmo-time-no-refine.txt"):
        shutil.copy(src / name, RES / name)
    for name in ("lmo-dev-main-only.json", "lmo-time-main-only.txt", "lmo-dev-no-tta.json", "lmo-time-no-tta.txt"):
        (RES / name).unlink(missing_ok=True)  # written by the session-6 version of run_accuracy.sh
    # optional: PC= and FAR= of run_accuracy.sh
    for name in ("synthetic-pc.json", "synthetic-mv-far.json", "synthetic-mv-far-no-refine.json",
                 "synthetic-mv-symmetry.json", "synthetic-mv-far-symmetry.json"):  # (and SYM=)
        if (src / name).exists():
            shutil.copy(src / name, RES / name)
        elif (RES / name).exists():
            (RES / name).unlink()  # a stale result of other weights
    for name in ("accuracy_curve.png", "per_object.png", "error_histogram.png", "report.md"):
        if (src / "lmo-dev" / name).exists():
            shutil.copy(src / "lmo-dev" / name, RES / f"lmo-dev-{name}")
    for i in range(4):
        shutil.copy(src / f"horse_{i:02d}.json", RES / f"horse_{i:02d}.json")

    syn = {k: json.loads((RES / f"synthetic-{k}.json").read_text())
           for k in ("mv", "mv-no-refine", "mv-no-tta", "mv-random-shape", "mv-bf16", "baseline", "pc", "mv-far",
                     "mv-far-no-refine", "mv-symmetry", "mv-far-symmetry")
           if (RES / f"synthetic-{k}.json").exists()}
    lmo = json.loads((RES / "lmo-dev.json").read_text())
    # the Baseline on lmo-dev: a run of its own (run_accuracy.sh writes lmo-dev-baseline.json)
    if (src / "lmo-dev-baseline.json").exists():
        shutil.copy(src / "lmo-dev-baseline.json", RES / "lmo-dev-baseline.json")
    else:
        (RES / "lmo-dev-baseline.json").unlink(missing_ok=True)
    lmo_separate = []
    if (RES / "lmo-dev-baseline.json").exists() and "baseline" not in (lmo.get("baselines") or {}):
        b = json.loads((RES / "lmo-dev-baseline.json").read_text())
        if b["n_instances"] != lmo["n_instances"] or b["filter"] != lmo["filter"]:
            raise SystemExit("lmo-dev-baseline.json was run on other instances than lmo-dev.json")
        keep = ("weights", "tta", "tta_passes", "refine", "n_instances", "acc_pi6", "median_err_deg", "add_01d",
                "median_add", "n_no_translation", "per_object", "mean_over_objects")
        lmo.setdefault("baselines", {})["baseline"] = {
            "description": "the Baseline weights in a run of their own, same instances (lmo-dev-baseline.json)",
            **{k: b.get(k) for k in keep}}
        lmo_separate.append("baseline")
        (RES / "lmo-dev.json").write_text(json.dumps(lmo, indent=1))
    lmo_reused = []
    if earlier and (Path(earlier) / "lmo-dev.json").exists():
        old = json.loads((Path(earlier) / "lmo-dev.json").read_text())
        for k, v in (old.get("baselines") or {}).items():
            if k not in (lmo.get("baselines") or {}):
                lmo.setdefault("baselines", {})[k] = v
                lmo_reused.append(k)
        if lmo_reused:
            lmo.setdefault("reused_from_earlier_run", lmo_reused)
            (RES / "lmo-dev.json").write_text(json.dumps(lmo, indent=1))
    t_all = (RES / "lmo-time.txt").read_text().strip()
    lmo_no_ref = json.loads((RES / "lmo-dev-no-refine.json").read_text())
    t_no_ref = (RES / "lmo-time-no-refine.txt").read_text().strip()
    w = syn["mv"]["weights"]
    cats = list(syn["mv"]["per_category"])

    L = ["# Accuracy", "",
         "Produced by `bash benchmarks/run_accuracy.sh WEIGHTS BASELINE TESTSET LMO OUT` and",
         "`python benchmarks/make_accuracy_md.py OUT` (this file and `results/accuracy/` are written by",
         "the second). Weights: `%s` (sha256 `%s`), trained by `pfs train --config` with, in turn,"
         " `benchmarks/train_configs/%s` (each starts from the one before)%s;"
         % (w["name"], str(w["sha256"])[:16], "`, `".join(STAGE_CONFIGS),
            f"; the refinement's comparator beside them (sha256 `{syn['mv']['refine_comparator_sha256'][:16]}`) "
            "trained by `pfs train-comparator` (docs/TRAINING.md)" if syn["mv"].get("refine_comparator_sha256") else ""),
         "Baseline: `benchmarks/train_configs/baseline.json`%s; PC: `pc.json`%s (neither ships: they are the "
         "comparisons). Budgets and what was tried: [trials.md](trials.md)."
         % tuple(f" (sha256 `{str(syn[k]['weights'].get('sha256'))[:16]}`)" if k in syn else "" for k in ("baseline", "pc")),
         "Test-time augmentation (`--tta`, the default of `pfs predict` and `pfs eval`: %s) and render-and-compare "
         "refinement (`--refine`, the default: docs/OUTPUT.md, `pfs_cli/predict/refine.py`) are on unless a row says "
         "otherwise; neither applies to the Baseline and PC models (no views, no match encoder)."
         % describe_tta(syn["mv"]), "",
         "## Novel objects, synthetic (`pfs eval synthetic`)", "",
         f"{syn['mv']['testset']['n_samples']} samples of {syn['mv']['testset']['n_meshes']} held-out meshes "
         f"(seed {syn['mv']['testset']['seed']}; Sweet Home 3D Vehicles and Characters held out whole, held-out "
         "pybullet and procedural shapes; textures and backgrounds not used in training). The meshes, in order: "
         "`benchmarks/sets/novel80.ids`; its header has the commands that rebuild the set. Acc_pi/6 (%) / MedErr (deg):", "",
         "| method | " + " | ".join(cats) + " | mean over categories | all samples |",
         "|---|" + "---|" * (len(cats) + 2)]
    rows = [("Baseline (no shape)", "baseline"), ("Ours (PC)", "pc"), ("Ours (MV)", "mv"),
            ("Ours (MV), no refinement", "mv-no-refine"),
            ("Ours (MV), the network alone (no test-time augmentation, no refinement)", "mv-no-tta"),
            ("Ours (MV), random shape, no refinement", "mv-random-shape"), ("Ours (MV), bf16 autocast, no refinement", "mv-bf16")]
    readme_rows = ["| method | Acc_pi/6 (%) | MedErr (deg) |", "|---|---|---|"]
    for label, k in rows:
        if k not in syn:
            L.append(f"| {label} | not trained (see trials.md) |" + " |" * (len(cats) + 1))
            continue
        r = syn[k]
        cells = [f"{f(r['per_category'][c]['acc_pi6'])} / {f(r['per_category'][c]['median_err_deg'])}" for c in cats]
        m, o = r["mean_over_categories"], r["overall"]
        L.append(f"| {label} | " + " | ".join(cells) + f" | {f(m['acc_pi6'])} / {f(m['median_err_deg'])} | "
                 f"{f(o['acc_pi6'])} / {f(o['median_err_deg'])} |")
        if k != "mv-bf16":
            readme_rows.append(f"| {label} | {f(o['acc_pi6'])} | {f(o['median_err_deg'])} |")
    if "mv-far" in syn:
        fr, ft = syn["mv-far"], dict(syn["mv-far"]["testset"])
        if "distance_radii" not in ft and Path(ft.get("dir", ""), "testset.json").exists():  # older reports
            ft["distance_radii"] = json.loads(Path(ft["dir"], "testset.json").read_text())["distance_radii"]
        L += ["", f"The same {ft['n_samples']} viewpoints of the same meshes seen from far away ("
              f"`pfs data build-testset --distance {','.join(f'{v:g}' for v in ft.get('distance_radii', []))}`, "
              f"in bounding-sphere radii; `FAR=DIR` of run_accuracy.sh; the set above: "
              f"{','.join(f'{v:g}' for v in syn['mv']['testset'].get('distance_radii', [2.2, 5.0]))}), the weak "
              f"perspective of most photos: Ours (MV) {f(fr['overall']['acc_pi6'])}% / "
              f"{f(fr['overall']['median_err_deg'])} deg"
              + (f"; without refinement {f(syn['mv-far-no-refine']['overall']['acc_pi6'])}% / "
                 f"{f(syn['mv-far-no-refine']['overall']['median_err_deg'])} deg." if "mv-far-no-refine" in syn else ".")]
        readme_rows.append(f"| Ours (MV), the same seen from far (weak perspective) | {f(fr['overall']['acc_pi6'])} | "
                           f"{f(fr['overall']['median_err_deg'])} |")
    L += symmetry_lines(syn)
    if reused:
        L += ["", "Taken from the earlier run (`--earlier`), unchanged files of rows that do not refine (the "
              "Baseline and PC have no match encoder; the others run with `--no-refine`), so the refinement "
              "of this run does not change them: " + ", ".join(f"`{n}`" for n in reused) + "."]
    if reused_refined:
        L += ["", "Taken from the earlier run (`--earlier`), refined rows of the same network and comparator "
              "(sha256 checked; only lmo-dev was re-run): " + ", ".join(f"`{n}`" for n in reused_refined) + "."]
    if lmo_reused:
        L += ["", "Taken from the earlier run (`--earlier`): the lmo-dev " + ", ".join(f"`{k}`" for k in lmo_reused)
              + " row, refined with the earlier run's refinement (it was not re-run)."]
    L += ["",
          "Targets of issue 6 for the default model: Ours (MV) >= 80% / <= 12 deg on novel objects, "
          "+10 points over the Baseline and over the random shape.", ""]
    by_elev = by_elevation_table(syn["mv"], src / "lmo-dev" / "report.json")
    if by_elev:
        L += ["Ours (MV) by the true camera elevation of the sample (`benchmarks/error_by_elevation.py` on the "
              "per-sample records of both reports):", "", *by_elev, ""]
    L += [
          "## Real photos: lmo-dev (`pfs eval bop`)", "",
          "```sh", "pfs eval bop ../shared/data/lmo-dev --objects 1,6,8,10 --min-visib 0.8 --box gt_visib \\",
          "    --weights WEIGHTS --random-shape --out OUT",
          "pfs eval bop ../shared/data/lmo-dev --objects 1,6,8,10 --min-visib 0.8 --box gt_visib --weights BASELINE",
          "```", "",
          f"{lmo['n_instances']} instances (visib_fract >= 0.8, ground-truth visible boxes, as the paper). "
          "Translation for ADD: estimated from the box, the intrinsics and the mesh (pfs predicts a rotation). "
          "Eggbox (10) is symmetric: ADD-S and the symmetry-aware rotation error. "
          + (f"The network crops the square of {lmo['crop_context']:g} x each box's longer side around its centre "
             "(`crop_context`, the framing of the training crops; docs/CONVENTIONS.md)."
             if lmo.get("crop_context") else "The network crops each box itself (resize-and-pad)."), "",
          "| object | n | Acc_pi/6 (%) | MedErr (deg) | ADD(-S)-0.1d (%) | paper ADD-0.1d, LINEMOD, no refinement |",
          "|---|---|---|---|---|---|"]
    for oid, r in lmo["per_object"].items():
        L.append(f"| {oid} {NAMES.get(str(oid), '')} | {r.get('n_instances', r.get('n', ''))} | {f(r['acc_pi6'])} | "
                 f"{f(r['median_err_deg'])} | {f(r['add_01d'])} | {PAPER_LINEMOD_ADD.get(str(oid), '')} |")
    mo = lmo.get("mean_over_objects", {})
    L.append(f"| **mean over objects** | | {f(mo.get('acc_pi6'))} | {f(mo.get('median_err_deg'))} | "
             f"{f(mo.get('add_01d'))} | 25.5 (mean of 13 objects) |")
    L.append(f"| all instances | {lmo['n_instances']} | {f(lmo['acc_pi6'])} | {f(lmo['median_err_deg'])} | "
             f"{f(lmo['add_01d'])} | |")
    L += ["", "Baselines on the same instances (all instances; the Baseline in a run of its own)"
          + ("; rows marked (earlier run) come from the earlier run given to make_accuracy_md.py:" if lmo_reused
             else ":"), "", "| method | Acc_pi/6 (%) | MedErr (deg) | ADD(-S)-0.1d (%) |",
          "|---|---|---|---|", f"| Ours (MV) | {f(lmo['acc_pi6'])} | {f(lmo['median_err_deg'])} | {f(lmo['add_01d'])} |"]
    for name, b in (lmo.get("baselines") or {}).items():
        label = f"{name} (earlier run)" if name in lmo_reused else name
        L.append(f"| {label} | {f(b.get('acc_pi6'))} | {f(b.get('median_err_deg'))} | {f(b.get('add_01d'))} |")
    ran_baselines = [k for k in (lmo.get("baselines") or {}) if k not in lmo_reused + lmo_separate]
    L += ["", "What differs from the paper's LINEMOD numbers: LM-O is the *occluded* scene (heavy clutter "
          "and occlusion, objects of 40-120 px), not LINEMOD's own test images; the paper trained on "
          "LINEMOD's real images (or ShapeNet renders), this model on synthetic renders of other objects "
          "only (none of these four objects, no real photos); the paper's ADD uses its own translation, "
          "this one is estimated from the box.", "",
          f"Without refinement (`--no-refine`, test-time augmentation on): Acc_pi/6 {f(lmo_no_ref['acc_pi6'])}%, "
          f"MedErr {f(lmo_no_ref['median_err_deg'])} deg, ADD(-S)-0.1d {f(lmo_no_ref['add_01d'])}%, in {t_no_ref} "
          "for the model alone (the session-4 target of 2 minutes holds only without refinement). The run above "
          f"took {t_all} with " + (" and ".join(f"the {k.replace('_', ' ')} baseline" for k in ran_baselines)
                                   or "no baseline") + " and the report (the random-shape baseline runs the predictor, "
          "refinement included, again). Single runs on a shared machine: indicative only.", "",
          "## The shipped samples", "",
          "`pfs predict samples/photos/horse_NN.jpg samples/horse.obj --bbox <ground-truth box>` with the default "
          "weights, rotation error against the ground truth in the photo's JSON:", "",
          "| photo | predicted (az, el, ip) | ground truth | error (deg) |", "|---|---|---|---|"]
    k = L.index("## The shipped samples")
    L[k:k] = confidence_lines(syn, lmo, syn.get("mv-no-refine"), lmo_no_ref) + section_lines()
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

    for i in range(4):
        p = json.loads((RES / f"horse_{i:02d}.json").read_text())
        g = json.loads((ROOT / "samples" / "photos" / f"horse_{i:02d}.json").read_text())
        vp, vg = p["viewpoint"], g["viewpoint"]
        err = geodesic_error_deg(viewpoint_to_rotation(Viewpoint.from_dict(vp)), viewpoint_to_rotation(Viewpoint.from_dict(vg)))
        L.append(f"| horse_{i:02d} | {vp['azimuth']:.0f}, {vp['elevation']:.0f}, {vp['inplane']:.0f} | "
                 f"{vg['azimuth']:.0f}, {vg['elevation']:.0f}, {vg['inplane']:.0f} | {err:.1f} |")
    del np
    (ROOT / "benchmarks" / "accuracy.md").write_text("\n".join(L) + "\n")
    # the README's summary table, between its markers (so that it is never typed by hand either)
    readme = ROOT / "README.md"
    text = readme.read_text()
    a, b = "<!-- accuracy-table:start -->", "<!-- accuracy-table:end -->"
    if a in text and b in text:
        bl = (lmo.get("baselines") or {})
        lm = (f"Real photos, lmo-dev ({lmo['n_instances']} instances of 4 objects never trained on, ground-truth "
              f"boxes): Ours (MV) Acc_pi/6 {f(lmo['acc_pi6'])}%, MedErr {f(lmo['median_err_deg'])} deg; "
              + "; ".join(f"{k.replace('_', ' ')} {f(v.get('acc_pi6'))}%"
                          + (" (earlier run)" if k in (lmo.get("reused_from_earlier_run") or []) else "")
                          for k, v in bl.items()) + ".")
        block = "\n".join([a, "", f"Novel objects, synthetic ({syn['mv']['testset']['n_samples']} samples of "
                           f"{syn['mv']['testset']['n_meshes']} held-out meshes), all samples:", "",
                           *readme_rows, "", lm, "", b])
        readme.write_text(text[:text.index(a)] + block + text[text.index(b) + len(b):])
    print("wrote benchmarks/accuracy.md")


def main_clean(out_dir: str, earlier: str | None = None) -> None:
    """:func:`main`, then OUT_DIR as it was: the files copied into it from the earlier run are removed again, so
    that a second run names them as taken from the earlier run too (they would pass for this run's otherwise)."""
    before = {p.name for p in Path(out_dir).iterdir()}
    try:
        main(out_dir, earlier)
    finally:
        for p in Path(out_dir).iterdir():
            if p.name not in before and p.is_file():
                p.unlink()


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) not in (1, 3) or (len(args) == 3 and args[1] != "--earlier"):
        sys.exit("usage: python benchmarks/make_accuracy_md.py OUT_DIR [--earlier DIR]")
    main_clean(args[0], args[2] if len(args) == 3 else None)

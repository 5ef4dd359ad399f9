"""Evaluation reports: report.json, report.md, plots (drawn with Pillow) and a contact sheet.

Every file is written atomically (:mod:`pfs_cli.io`: a temporary file in the same folder, then a rename).
Inputs are the summary and the per-instance records made by :func:`pfs_cli.evaluate.bop.run_bop_eval`
(one list of records per method; the first method is the one evaluated, the others baselines).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..io import write_text_atomic

REPORT_JSON = "report.json"
REPORT_MD = "report.md"
ACCURACY_PNG = "accuracy_curve.png"
HISTOGRAM_PNG = "error_histogram.png"
PER_OBJECT_PNG = "per_object.png"
CONTACT_PNG = "contact_sheet.png"

PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75)]
PRED_COLOR = (40, 220, 60)  # overlay of the predicted pose
GT_COLOR = (230, 40, 200)  # overlay of the true pose


# --- atomic files --------------------------------------------------------------------------------


def jsonable(x):
    """numpy scalars/arrays -> Python, non-finite floats -> None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


# --- report.json and report.md -------------------------------------------------------------------


def write_report(out_dir, doc: dict, markdown: str) -> dict:
    """Write ``out_dir``/report.json (``doc`` through :func:`jsonable`: NaN -> null) and report.md
    (``markdown``), each atomically; returns {"report_json": path, "report_md": path}. Used by every
    evaluation (BOP: :func:`bop_report_doc` + :func:`markdown_report`; the synthetic test set)."""
    out = Path(out_dir)
    write_text_atomic(out / REPORT_JSON, json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    write_text_atomic(out / REPORT_MD, markdown)
    return {"report_json": str(out / REPORT_JSON), "report_md": str(out / REPORT_MD)}


def bop_report_doc(summary: dict, records: dict[str, list[dict]]) -> dict:
    """The BOP report.json: the summary + every instance of every method (the first is the one evaluated)."""
    names = list(records)
    return {"summary": summary, "instances": records[names[0]], "baselines": {n: records[n] for n in names[1:]}}


def _fmt(v, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _methods(summary: dict) -> list[tuple[str, dict]]:
    return [(summary["method"], summary)] + list(summary.get("baselines", {}).items())


def markdown_report(summary: dict) -> str:
    """The paper-style tables: rows are methods, columns objects, their mean and all instances."""
    obj_ids = list(summary["per_object"])
    sym = {o for o in obj_ids if summary["per_object"][o].get("symmetric")}
    cols = [f"obj {o}{'*' if o in sym else ''}" for o in obj_ids] + ["mean", "all"]
    f = summary["filter"]
    c = summary.get("counts", {})
    w = summary.get("weights") or {}
    t = summary.get("timing", {})
    lines = [
        f"# BOP evaluation: {Path(summary['dataset']).name} / {summary['split']}",
        "",
        f"- Instances: {summary['n_instances']} of {c.get('n_annotated', '?')} annotated "
        f"(objects {', '.join(map(str, f['objects']))}; visib_fract >= {f['min_visib']:g}; "
        f"removed: {c.get('other_objects', 0)} other objects, {c.get('below_min_visib', 0)} less visible, "
        f"{c.get('no_box', 0)} without a box)",
        f"- Boxes: {summary['box_source']}",
        f"- Method: {summary['method']}, weights {w.get('name', '?')} (sha256 {str(w.get('sha256', '?'))[:12]})",
        f"- Frame: {summary['frame']}",
        f"- Translation (for ADD): {summary['translation_source']}",
        "- `*` symmetric object: ADD-S and the symmetry-aware rotation error. "
        "`mean`: mean over objects (the paper's column); `all`: over all instances.",
        f"- Symmetries (--symmetry {summary.get('symmetry', 'auto')}): "
        + ", ".join(f"obj {o} {summary['per_object'][o].get('symmetry_kind', '?')} "
                    f"({summary['per_object'][o].get('symmetry_source', '?')}; detected "
                    f"{summary['per_object'][o].get('detected_kind')})" for o in obj_ids),
    ]
    if t:
        ps = t.get("predict_s", {})
        lines.append(
            f"- Time: {_fmt(t.get('total_s'))} s in all, prediction "
            + ", ".join(f"{k} {_fmt(v)} s" for k, v in ps.items())
            + f"; {_fmt(t.get('per_instance_ms'))} ms per instance"
        )
    for note in summary.get("notes", []):
        lines.append(f"- Note: {note}")
    counts_row = "| n | " + " | ".join(str(summary["per_object"][o]["n_instances"]) for o in obj_ids)
    counts_row += f" | | {summary['n_instances']} |"
    tables = [
        ("Acc_pi/6 (%, higher is better)", "acc_pi6", 1),
        ("MedErr (deg, lower is better)", "median_err_deg", 1),
        ("ADD(-S)-0.1d (%, higher is better)", "add_01d", 1),
    ]
    if any(s.get("add_01d_box") is not None for _, s in _methods(summary)):
        tables.append(("ADD(-S)-0.1d with the box's translation, before its refinement (%)", "add_01d_box", 1))
    for title, key, digits in tables:
        lines += ["", f"## {title}", "", "| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        if key == "acc_pi6":
            lines.append(counts_row)
        for name, s in _methods(summary):
            vals = [s["per_object"].get(o, {}).get(key) for o in obj_ids]
            vals += [s.get("mean_over_objects", {}).get(key), s.get(key)]
            lines.append(f"| {name} | " + " | ".join(_fmt(v, digits) for v in vals) + " |")
    from .confidence import confidence_markdown

    lines += confidence_markdown(summary)
    base = summary.get("baselines", {})
    if base:
        lines += ["", "Baselines:"]
        lines += [f"- {n}: {b.get('description', '')}" for n, b in base.items()]
    files = summary.get("files") or {}
    figs = [(k, v) for k, v in files.items() if v and str(v).endswith(".png")]
    if figs:
        lines += ["", "## Figures", ""]
        lines += [f"![{k}]({Path(v).name})" for k, v in figs]
    return "\n".join(lines) + "\n"


# --- plots with Pillow ---------------------------------------------------------------------------


def _font(size: int = 13):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


class Plot:
    """A minimal x-y plot on a Pillow image: data -> pixel mapping, axes, lines, bars, legend."""

    def __init__(self, img, box, xlim, ylim, title="", xlabel="", ylabel=""):
        from PIL import ImageDraw

        self.img, self.d = img, ImageDraw.Draw(img)
        self.x0, self.y0, self.x1, self.y1 = box  # pixel box of the plotting area
        self.xlim, self.ylim = xlim, ylim
        self.font, self.small = _font(14), _font(12)
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel

    def px(self, x):
        return self.x0 + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.x1 - self.x0)

    def py(self, y):
        return self.y1 - (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.y1 - self.y0)

    def axes(self, xticks, yticks, xticklabels=None):
        d = self.d
        for yv in yticks:
            y = self.py(yv)
            d.line([(self.x0, y), (self.x1, y)], fill=(225, 225, 225))
            d.text((self.x0 - 6, y), f"{yv:g}", fill="black", font=self.small, anchor="rm")
        labels = xticklabels or [f"{v:g}" for v in xticks]
        for xv, lab in zip(xticks, labels):
            x = self.px(xv)
            d.line([(x, self.y1), (x, self.y1 + 4)], fill="black")
            d.text((x, self.y1 + 6), lab, fill="black", font=self.small, anchor="ma")
        d.rectangle([self.x0, self.y0, self.x1, self.y1], outline="black")
        d.text(((self.x0 + self.x1) / 2, self.y0 - 10), self.title, fill="black", font=self.font, anchor="md")
        d.text(((self.x0 + self.x1) / 2, self.y1 + 26), self.xlabel, fill="black", font=self.font, anchor="ma")
        if self.ylabel:
            from PIL import Image, ImageDraw

            tw = int(d.textlength(self.ylabel, font=self.font)) + 4
            lab = Image.new("RGB", (tw, 18), "white")
            ImageDraw.Draw(lab).text((2, 1), self.ylabel, fill="black", font=self.font)
            lab = lab.rotate(90, expand=True)
            self.img.paste(lab, (int(self.x0 - 58), int((self.y0 + self.y1) / 2 - tw / 2)))

    def line(self, xs, ys, color, width=2, dashed=False):
        pts = [(self.px(x), self.py(y)) for x, y in zip(xs, ys) if y is not None and math.isfinite(y)]
        if dashed:
            for a, b in zip(pts[::2], pts[1::2]):
                self.d.line([a, b], fill=color, width=width)
        elif len(pts) > 1:
            self.d.line(pts, fill=color, width=width, joint="curve")

    def bar(self, xa, xb, y, fill, outline=None):
        if y is None or not math.isfinite(y):
            return
        self.d.rectangle([self.px(xa), self.py(max(y, self.ylim[0])), self.px(xb), self.py(self.ylim[0])], fill=fill, outline=outline)

    def legend(self, items, corner="br"):
        if not items:
            return
        h = 18
        wmax = max(int(self.d.textlength(t, font=self.small)) for t, _ in items) + 34
        x = self.x1 - wmax - 8 if corner.endswith("r") else self.x0 + 8
        y = self.y1 - h * len(items) - 8 if corner.startswith("b") else self.y0 + 8
        self.d.rectangle([x - 4, y - 4, x + wmax, y + h * len(items)], fill="white", outline=(160, 160, 160))
        for n, (text, color) in enumerate(items):
            yy = y + n * h + h / 2
            self.d.line([(x, yy), (x + 22, yy)], fill=color, width=4)
            self.d.text((x + 28, yy), text, fill="black", font=self.small, anchor="lm")


def _rot_errors(records: list[dict]) -> np.ndarray:
    return np.array([r["errors"]["rot_deg"] for r in records], dtype=np.float64)


def plot_accuracy_curve(records: dict[str, list[dict]], path) -> str:
    """Cumulative accuracy (percent of instances with rotation error below a threshold) per method."""
    from PIL import Image

    from .metrics import ACC_THRESHOLD_DEG, accuracy_curve_pct

    img = Image.new("RGB", (720, 460), "white")
    p = Plot(img, (80, 40, 700, 390), (0, 180), (0, 100), "Cumulative rotation accuracy",
              "rotation error threshold (deg)", "instances below threshold (%)")
    p.axes(range(0, 181, 30), range(0, 101, 20))
    p.line([ACC_THRESHOLD_DEG] * 2, [0, 100], (120, 120, 120), width=1)
    p.d.text((p.px(ACC_THRESHOLD_DEG) + 4, p.py(97)), "pi/6", fill=(90, 90, 90), font=p.small)
    th = np.arange(0.0, 180.5, 1.0)
    items = []
    for n, (name, recs) in enumerate(records.items()):
        color = PALETTE[n % len(PALETTE)]
        curve = accuracy_curve_pct(_rot_errors(recs), th)
        p.line(th, curve, color, width=3 if n == 0 else 2)
        acc = float(accuracy_curve_pct(_rot_errors(recs), [ACC_THRESHOLD_DEG])[0])
        items.append((f"{name} (Acc_pi/6 {acc:.1f}%)", color))
    p.legend(items, "br")
    from ..images import save_image_atomic

    save_image_atomic(img, path)
    return str(path)


def plot_error_histogram(records: dict[str, list[dict]], path, bin_deg: float = 10.0) -> str:
    """Histogram of rotation errors (percent of instances per bin): the method filled, baselines outlined."""
    from PIL import Image

    img = Image.new("RGB", (720, 460), "white")
    edges = np.arange(0.0, 180.0 + bin_deg, bin_deg)
    hists = {}
    for name, recs in records.items():
        e = _rot_errors(recs)
        h, _ = np.histogram(np.clip(e, 0, 180 - 1e-9), bins=edges)
        hists[name] = 100.0 * h / max(1, len(e))
    top = max(10.0, math.ceil(max(float(h.max()) for h in hists.values()) / 10.0) * 10.0)
    p = Plot(img, (80, 40, 700, 390), (0, 180), (0, top), "Rotation error histogram",
              "rotation error (deg)", "instances (%)")
    p.axes(range(0, 181, 30), np.linspace(0, top, 6).round(1).tolist())
    items = []
    for n, (name, h) in enumerate(hists.items()):
        color = PALETTE[n % len(PALETTE)]
        if n == 0:  # the method: filled bars
            light = tuple(int(c + (255 - c) * 0.35) for c in color)
            for b in range(len(h)):
                p.bar(edges[b] + 0.5, edges[b + 1] - 0.5, float(h[b]), fill=light, outline=color)
        else:  # baselines: a step outline from (0, 0) to (180, 0)
            pts = [(p.px(edges[0]), p.py(0))]
            for b in range(len(h)):
                pts += [(p.px(edges[b]), p.py(float(h[b]))), (p.px(edges[b + 1]), p.py(float(h[b])))]
            pts.append((p.px(edges[-1]), p.py(0)))
            p.d.line(pts, fill=color, width=2)
        items.append((name, color))
    p.legend(items, "tr")
    from ..images import save_image_atomic

    save_image_atomic(img, path)
    return str(path)


def plot_per_object(summary: dict, path) -> str:
    """Grouped bars per object (and the mean over objects): Acc_pi/6 and ADD(-S)-0.1d, one bar per method."""
    from PIL import Image

    methods = _methods(summary)
    obj_ids = list(summary["per_object"])
    groups = obj_ids + ["mean"]
    width = max(720, 120 + 70 * len(groups) * 2)
    img = Image.new("RGB", (width, 500), "white")
    half = width // 2
    for panel, (key, title) in enumerate((("acc_pi6", "Acc_pi/6 (%)"), ("add_01d", "ADD(-S)-0.1d (%)"))):
        x0 = 70 + panel * half
        labels = [f"obj {o}{'*' if summary['per_object'][o].get('symmetric') else ''}" for o in obj_ids] + ["mean"]
        p = Plot(img, (x0, 40, x0 + half - 100, 400), (0, len(groups)), (0, 100), title, "", "percent" if panel == 0 else "")
        p.axes([g + 0.5 for g in range(len(groups))], range(0, 101, 20), labels)
        nb = len(methods)
        bw = 0.8 / nb
        for m, (_name, s) in enumerate(methods):
            color = PALETTE[m % len(PALETTE)]
            for g, o in enumerate(groups):
                v = s.get("mean_over_objects", {}).get(key) if o == "mean" else s["per_object"].get(o, {}).get(key)
                xa = g + 0.1 + m * bw
                p.bar(xa, xa + bw * 0.92, v, fill=color)
                if v is not None and math.isfinite(v):
                    p.d.text((p.px(xa + bw * 0.46), p.py(v) - 2), f"{v:.0f}", fill="black", font=_font(10), anchor="md")
    x = 70
    for m, (name, _) in enumerate(methods):  # legend, one line under both panels
        color = PALETTE[m % len(PALETTE)]
        d = p.d
        d.rectangle([x, 462, x + 22, 474], fill=color)
        d.text((x + 28, 468), name, fill="black", font=_font(12), anchor="lm")
        x += 40 + int(d.textlength(name, font=_font(12)))
    from ..images import save_image_atomic

    save_image_atomic(img, path)
    return str(path)


# --- contact sheet -------------------------------------------------------------------------------


def _overlay(image, mesh, R_orig2cam, t_orig2cam, intrinsics, renderer, color):
    """The mesh (file-frame pose, file units) rendered with ``intrinsics``, blended on ``image`` in ``color``."""
    from PIL import Image

    from ..overlay import blend_render

    R_norm2cam, t_norm2cam_orig_units = mesh.pose_to_norm_file_units(R_orig2cam, t_orig2cam)
    res = renderer.render(mesh, R_norm2cam, t_norm2cam_orig_units * mesh.scale, intrinsics, style="grey")
    return Image.fromarray(blend_render(np.asarray(image.convert("RGB")), res, tint=color, contour=color))


def contact_sheet(records: list[dict], meshes: dict, dataset_root, path, n: int = 6, cell: int = 160) -> str:
    """Best and worst ``n`` instances by rotation error: per instance the crop, the mesh in the
    predicted pose (green) and in the true pose (magenta), with a caption."""
    from PIL import Image, ImageDraw

    from ..camera import Intrinsics, bbox_center, crop_transform, ray_direction, square_box, translation_on_ray
    from ..images import load_image, resize_and_pad, save_image_atomic
    from ..render import Renderer

    order = sorted(range(len(records)), key=lambda i: records[i]["errors"]["rot_deg"])
    n = max(1, min(n, (len(order) + 1) // 2))
    best = order[:n]
    worst = [i for i in order[::-1] if i not in best][:n]
    blocks = [("best", best), ("worst", worst)]
    cap = 30
    head = 26
    sheet = Image.new("RGB", (2 * 3 * cell + 20, head + n * (cell + cap)), "white")
    d = ImageDraw.Draw(sheet)
    font = _font(12)
    images: dict[str, object] = {}
    with Renderer() as renderer:
        for b, (title, idx) in enumerate(blocks):
            bx = b * (3 * cell + 20)
            d.text((bx + 3 * cell / 2, 4), f"{title} {len(idx)} (crop | predicted, green | true, magenta)",
                   fill="black", font=_font(14), anchor="ma")
            for row, i in enumerate(idx):
                r = records[i]
                if r["rgb_path"] not in images:
                    images[r["rgb_path"]] = load_image(Path(dataset_root) / r["rgb_path"])
                img = images[r["rgb_path"]]
                box = square_box(r["bbox_xywh"], 1.4)
                ct = crop_transform(box, cell)
                crop = resize_and_pad(img, box, cell)
                K = Intrinsics(**r["intrinsics"]).K
                intr = ct.crop_intrinsics(K)
                mesh = meshes[r["obj_id"]]
                R_gt, t_gt = np.array(r["gt"]["R_obj2cam"]), np.array(r["gt"]["t_obj2cam"])
                R_p = np.array(r["pred"]["R_obj2cam"])
                t_p = r["pred"]["t_obj2cam"]
                if t_p is None:  # no translation: draw at the true depth on the box ray
                    t_p = translation_on_ray(ray_direction(bbox_center(r["bbox_xywh"]), K), float(t_gt[2]))
                t_p = np.asarray(t_p, dtype=np.float64)
                panels = [crop]
                for R_orig2cam, t_orig2cam, color in ((R_p, t_p, PRED_COLOR), (R_gt, t_gt, GT_COLOR)):
                    panels.append(_overlay(crop, mesh, R_orig2cam, t_orig2cam, intr, renderer, color))
                y = head + row * (cell + cap)
                for c, pnl in enumerate(panels):
                    sheet.paste(pnl.convert("RGB").resize((cell, cell)), (bx + c * cell, y))
                e = r["errors"]
                add = "–" if e["add"] is None else f"{e['add']:.0f}"
                text = (f"obj {r['obj_id']}  scene {r['scene_id']} im {r['im_id']}  rot {e['rot_deg']:.1f} deg  "
                        f"{e['add_metric']} {add} {'ok' if e['add_ok'] else 'x'}")
                d.text((bx + 2, y + cell + 3), text, fill="black", font=font)
    save_image_atomic(sheet, path)
    return str(path)


def write_figures(out_dir, summary: dict, records: dict[str, list[dict]], *, meshes: dict, dataset_root,
                  contact_sheet_n: int = 6, progress=None) -> dict:
    """The plots and the contact sheet; returns {kind: path (or None when it could not be drawn)}."""
    from ..render import RenderError

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "accuracy_curve": plot_accuracy_curve(records, out / ACCURACY_PNG),
        "error_histogram": plot_error_histogram(records, out / HISTOGRAM_PNG),
        "per_object": plot_per_object(jsonable(summary), out / PER_OBJECT_PNG),
    }
    if progress:
        progress("report", 1, 2)
    files["contact_sheet"] = None
    if contact_sheet_n > 0:
        main = records[next(iter(records))]
        try:
            files["contact_sheet"] = contact_sheet(main, meshes, dataset_root, out / CONTACT_PNG, n=contact_sheet_n)
        except RenderError as e:
            summary.setdefault("notes", []).append(f"contact sheet not drawn: {e}")
    if progress:
        progress("report", 2, 2)
    return files

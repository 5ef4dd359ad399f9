"""How well ``confidence.overall`` tells right answers from wrong ones: the metrics and the two figures.

A *hit* is a rotation error below 30 deg (symmetry-aware where the evaluation knows the symmetry), the
event ``confidence.overall`` is calibrated to (:mod:`pfs_cli.predict.confidence`).

* :func:`confidence_metrics`: ``confidence_auroc`` (hits against misses: the probability that a random hit
  is more confident than a random miss, ties half), ``ece`` (expected calibration error over 10 equal-width
  bins of confidence, |accuracy - mean confidence| weighted by the bin's share), ``acc_pi6_at_coverage``
  (Acc_pi/6 of the most confident 50% and 80% of the answers) and the bins of the reliability diagram.
* :func:`plot_reliability` and :func:`plot_coverage`: reliability.png (accuracy per confidence bin against
  the diagonal, with counts) and coverage.png (accuracy of the most confident share, against the share).
"""

from __future__ import annotations

import math

import numpy as np

from ..predict.confidence import HIT_THRESHOLD_DEG

RELIABILITY_PNG = "reliability.png"
COVERAGE_PNG = "coverage.png"
ECE_BINS = 10
COVERAGES_PCT = (50, 80)


def auroc(scores, hits) -> float | None:
    """Area under the ROC curve of ``scores`` for ``hits`` (Mann-Whitney, ties counted half); None without
    both classes."""
    s, h = np.asarray(scores, dtype=np.float64), np.asarray(hits, dtype=bool)
    pos, neg = s[h], s[~h]
    if not len(pos) or not len(neg):
        return None
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    allv = np.concatenate([pos, neg])[order]
    ranks = np.empty(len(allv))
    i = 0
    while i < len(allv):  # average ranks of ties
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[i : j + 1] = 0.5 * (i + j) + 1.0
        i = j + 1
    r = np.empty(len(allv))
    r[order] = ranks
    return float((r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0) / (len(pos) * len(neg)))


def reliability_bins(conf, hits, n_bins: int = ECE_BINS) -> list[dict]:
    """Per equal-width confidence bin: its range, count, mean confidence and accuracy (None when empty)."""
    c, h = np.asarray(conf, dtype=np.float64), np.asarray(hits, dtype=np.float64)
    idx = np.minimum((c * n_bins).astype(int), n_bins - 1)
    out = []
    for b in range(n_bins):
        m = idx == b
        out.append({"lo": b / n_bins, "hi": (b + 1) / n_bins, "n": int(m.sum()),
                    "mean_confidence": float(c[m].mean()) if m.any() else None,
                    "accuracy": float(h[m].mean()) if m.any() else None})
    return out


def accuracy_at_coverage(conf, hits, coverage_pct: float) -> float | None:
    """Acc_pi/6 (%) of the ``coverage_pct`` % most confident answers."""
    c, h = np.asarray(conf, dtype=np.float64), np.asarray(hits, dtype=np.float64)
    if not len(c):
        return None
    k = max(1, int(math.ceil(len(c) * coverage_pct / 100.0)))
    return float(100.0 * h[np.argsort(-c, kind="mergesort")[:k]].mean())


def confidence_metrics(conf, rot_errors_deg) -> dict:
    """The summary's confidence fields for answers with ``conf`` (``confidence.overall``; None entries are
    left out) and their rotation errors. All None when no answer has a confidence."""
    pairs = [(float(c), float(e)) for c, e in zip(conf, rot_errors_deg) if c is not None and e is not None
             and math.isfinite(float(e))]
    if not pairs:
        return {"confidence_auroc": None, "ece": None, "acc_pi6_at_coverage": None, "confidence_n": 0,
                "reliability": None}
    c = np.array([p[0] for p in pairs])
    hits = np.array([p[1] < HIT_THRESHOLD_DEG for p in pairs])
    bins = reliability_bins(c, hits)
    ece = sum(b["n"] / len(c) * abs(b["accuracy"] - b["mean_confidence"]) for b in bins if b["n"])
    return {"confidence_auroc": auroc(c, hits), "ece": float(ece),
            "acc_pi6_at_coverage": {str(p): accuracy_at_coverage(c, hits, p) for p in COVERAGES_PCT},
            "mean_confidence": float(c.mean()), "confidence_n": int(len(c)), "reliability": bins}


def confidence_markdown(m: dict) -> list[str]:
    """report.md lines of the confidence fields (empty without confidences)."""
    if not m or not m.get("confidence_n"):
        return []
    cov = m["acc_pi6_at_coverage"]
    au = m["confidence_auroc"]
    return ["", "## Confidence (confidence.overall: P(rotation error < 30 deg))", "",
            f"- AUROC (hits vs misses): {'–' if au is None else f'{au:.3f}'}; ECE (10 bins): {m['ece']:.3f}; "
            f"mean confidence {m['mean_confidence']:.3f} over {m['confidence_n']} answers",
            f"- Acc_pi/6 of the most confident 50%: {cov['50']:.1f}%, 80%: {cov['80']:.1f}%"]


def plot_reliability(m: dict, path) -> str:
    """reliability.png: accuracy per confidence bin (bars, with counts) against perfect calibration."""
    from PIL import Image

    from ..images import save_image_atomic
    from .report import PALETTE, Plot

    img = Image.new("RGB", (620, 460), "white")
    p = Plot(img, (80, 40, 600, 390), (0, 1), (0, 100), f"Reliability (ECE {m['ece']:.3f})",
             "confidence.overall", "answers right (%)")
    p.axes([0, 0.2, 0.4, 0.6, 0.8, 1.0], range(0, 101, 20))
    color = PALETTE[0]
    light = tuple(int(c + (255 - c) * 0.45) for c in color)
    for b in m["reliability"]:
        if b["n"]:
            p.bar(b["lo"] + 0.005, b["hi"] - 0.005, 100.0 * b["accuracy"], fill=light, outline=color)
            p.d.text((p.px((b["lo"] + b["hi"]) / 2), p.py(100.0 * b["accuracy"]) - 3), str(b["n"]), fill="black",
                     font=p.small, anchor="md")
    p.line([0, 1], [0, 100], (120, 120, 120), width=1)
    p.legend([("accuracy per bin (count above)", color), ("perfect calibration", (120, 120, 120))], "tl")
    save_image_atomic(img, path)
    return str(path)


def plot_coverage(conf, rot_errors_deg, path) -> str:
    """coverage.png: Acc_pi/6 of the most confident share of the answers, against that share."""
    from PIL import Image

    from ..images import save_image_atomic
    from .report import PALETTE, Plot

    pairs = [(float(c), float(e)) for c, e in zip(conf, rot_errors_deg) if c is not None and e is not None]
    c = np.array([q[0] for q in pairs])
    h = np.array([q[1] < HIT_THRESHOLD_DEG for q in pairs], dtype=np.float64)
    order = np.argsort(-c, kind="mergesort")
    cum = 100.0 * np.cumsum(h[order]) / np.arange(1, len(h) + 1)
    share = 100.0 * np.arange(1, len(h) + 1) / len(h)
    img = Image.new("RGB", (620, 460), "white")
    p = Plot(img, (80, 40, 600, 390), (0, 100), (0, 100), "Accuracy against coverage",
             "most confident answers kept (%)", "Acc_pi/6 of those kept (%)")
    p.axes(range(0, 101, 20), range(0, 101, 20))
    p.line(share, cum, PALETTE[0], width=3)
    p.line([0, 100], [100.0 * h.mean()] * 2, (120, 120, 120), width=1)
    p.legend([("kept by confidence.overall", PALETTE[0]), (f"all answers ({100.0 * h.mean():.1f}%)", (120, 120, 120))],
             "bl")
    save_image_atomic(img, path)
    return str(path)


def write_confidence_figures(out_dir, m: dict, conf, rot_errors_deg) -> dict:
    """Both figures in ``out_dir`` when there are confidences; {kind: path or None}."""
    from pathlib import Path

    if not m or not m.get("confidence_n"):
        return {"reliability": None, "coverage": None}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {"reliability": plot_reliability(m, out / RELIABILITY_PNG),
            "coverage": plot_coverage(conf, rot_errors_deg, out / COVERAGE_PNG)}

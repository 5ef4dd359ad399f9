"""Fit the confidence of answers in found boxes (the calibration's ``detected`` models) on validation evaluations.

Input: report.json files of ``pfs eval bop SET --box detect --out DIR`` runs on the VALIDATION find sets: with
refinement on (the defaults) for the ``detected`` model, with ``--no-refine`` for ``detected_network``
(``--answers network``). Each record carries the answer's ``confidence_features``, the localiser's ``score``
and ``margin``, and the rotation error. The answer's own calibrated confidence is recomputed from its features
with the shipped calibration's ``refined`` or ``network`` model (what ``pfs predict`` computes before it weighs the
box in), so the fit does not depend on whether the reports were made with a detected model or not. Fitted: a logistic
model of a hit (error < 30 deg) on :data:`pfs_cli.predict.confidence.DETECTED_FEATURES`. Scored by 5-fold
cross-validation over all records and by fitting on each report and scoring the other.

    python benchmarks/fit_detected_confidence.py V1/report.json V2/report.json [--answers refined|network] [--write]

With ``--write`` the model is added to the shipped calibration (its other models unchanged) and the weights'
manifest names the new file. Test-set reports are never inputs here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pfs_cli.evaluate.confidence import confidence_metrics
from pfs_cli.predict.confidence import DETECTED_FEATURES, HIT_THRESHOLD_DEG, Calibration, detected_features, fit_logistic


def load(report: str, calibration: Calibration, refined: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(features [N, 3] in DETECTED_FEATURES order, rotation errors [N], the answers' own confidences [N], the
    report's dataset) of the refined answers (``refined``) or the network's own."""
    doc = json.loads(Path(report).read_text())
    recs = doc["instances"]
    rows, err, own = [], [], []
    for r in recs:
        feats, loc = r["pred"].get("confidence_features") or {}, r.get("localisation")
        if not feats or ("margin" in feats) != refined or loc is None:
            continue
        c = calibration.overall(feats)
        d = detected_features(c, loc["score"], loc["margin"])
        rows.append([d[k] for k in DETECTED_FEATURES])
        err.append(float(r["errors"]["rot_deg"]))
        own.append(c)
    if not rows:
        sys.exit(f"{report}: no {'refined' if refined else 'network'} answers with a localisation (run `pfs eval bop "
                 f"SET --box detect --out DIR`{'' if refined else ' --no-refine'})")
    return np.array(rows), np.array(err), np.array(own), doc["summary"].get("dataset")


def scores(conf, err) -> dict:
    m = confidence_metrics(list(conf), list(err))
    return {k: m[k] for k in ("confidence_auroc", "ece", "acc_pi6_at_coverage", "mean_confidence", "confidence_n")}


def predict(model, X) -> list[float]:
    return [model.probability(dict(zip(model.features, x))) for x in X]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", help="report.json of `pfs eval bop --box detect` validation runs")
    ap.add_argument("--weights", default="pfs-mv-default")
    ap.add_argument("--l2", type=float, default=1.0)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--answers", choices=("refined", "network"), default="refined",
                    help="refined (the detected model) or network (--no-refine runs: detected_network)")
    ap.add_argument("--write", action="store_true", help="add the model to the calibration beside the weights")
    a = ap.parse_args()
    from pfs_cli.weights import calibration_path, resolve_weights

    weights = resolve_weights(a.weights)
    shipped = Calibration.read(calibration_path(weights))
    data = [load(r, shipped, a.answers == "refined") for r in a.reports]
    X, err, own = (np.concatenate([d[k] for d in data]) for k in range(3))
    hit = err < HIT_THRESHOLD_DEG
    fold = np.random.default_rng(0).integers(0, a.folds, len(X))
    cv = np.zeros(len(X))
    for f in range(a.folds):
        m = fit_logistic(X[fold != f], hit[fold != f], DETECTED_FEATURES, l2=a.l2)
        cv[fold == f] = predict(m, X[fold == f])
    out = {"records": int(len(X)), "acc_pi6": round(100.0 * float(hit.mean()), 2),
           "the answer's own confidence": scores(own, err), f"{a.folds}-fold": scores(cv, err)}
    if len(data) == 2:
        for i, j in ((0, 1), (1, 0)):
            m = fit_logistic(data[i][0], data[i][1] < HIT_THRESHOLD_DEG, DETECTED_FEATURES, l2=a.l2)
            out[f"fit {Path(a.reports[i]).parent.name} -> {Path(a.reports[j]).parent.name}"] = \
                scores(predict(m, data[j][0]), data[j][1])
            out[f"own confidence on {Path(a.reports[j]).parent.name}"] = scores(data[j][2], data[j][1])
    model = fit_logistic(X, hit, DETECTED_FEATURES, l2=a.l2)
    out["coef"] = dict(zip(model.features, np.round(model.coef, 3).tolist()))
    print(json.dumps(out, indent=1))
    if a.write:
        import dataclasses

        from pfs_cli.weights import read_manifest, save_calibration

        key = "detected" if a.answers == "refined" else "detected_network"
        prov = {**shipped.provenance, key: {
            "fit": "logistic regression (Newton, L2 %g on standardised features), hit = error < %g deg"
                   % (a.l2, HIT_THRESHOLD_DEG),
            "reports": a.reports, "datasets": [d[3] for d in data],
            "command": "python benchmarks/fit_detected_confidence.py " + " ".join(sys.argv[1:])}}
        metrics = dict((read_manifest(weights).get("confidence") or {}).get("metrics") or {})
        metrics[f"{key}_validation"] = out
        path = save_calibration(dataclasses.replace(shipped, provenance=prov, **{key: model}), weights, metrics=metrics)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""Fit the confidence calibration (pfs_cli.predict.confidence) on validation evaluations and ship it.

Input: report.json files of ``pfs eval synthetic`` runs with refinement on the VALIDATION sets: their samples
carry each answer's ``confidence_features``, its error ``err_deg`` (the ``refined`` model's target) and the
network's own answer ``network_pred_deg``, whose error against ``true_deg`` is the ``network`` model's target
(the network's features are the same with and without refinement: its pass is the same). A hit is an error
below 30 deg. The two sets are also crossed (fit on one, score the other) so the report shows what the fit
does on answers it did not see.

    python benchmarks/fit_confidence.py V1/report.json V2/report.json [--weights pfs-mv-default] [--write]

Without ``--write`` it only prints; with it, the calibration is written beside the weights and named in
their manifest (pfs_cli.weights.save_calibration). Test-set reports are never inputs here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pfs_cli.evaluate.confidence import confidence_metrics
from pfs_cli.predict.confidence import (HIT_THRESHOLD_DEG, NETWORK_FEATURES, REFINED_FEATURES, Calibration,
                                        fit_logistic)


def network_error_deg(sample: dict) -> float:
    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

    return float(geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*sample["network_pred_deg"])),
                                    viewpoint_to_rotation(Viewpoint(*sample["true_deg"]))))


def load(report: str, features) -> tuple[np.ndarray, np.ndarray]:
    samples = json.loads(Path(report).read_text())["samples"]
    rows = [s for s in samples if s.get("confidence_features") and "margin" in s["confidence_features"]]
    if not rows:
        sys.exit(f"{report}: no refined confidence_features in its samples (run `pfs eval synthetic` with this pfs, "
                 "refinement on)")
    X = np.array([[float(s["confidence_features"][k]) for k in features] for s in rows])
    refined = "margin" in features
    err = np.array([float(s["err_deg"]) if refined else network_error_deg(s) for s in rows])
    return X, err


def fit_and_score(reports, features, l2: float) -> tuple[object, dict]:
    data = [load(r, features) for r in reports]
    X = np.vstack([d[0] for d in data])
    err = np.concatenate([d[1] for d in data])
    model = fit_logistic(X, err < HIT_THRESHOLD_DEG, features, l2=l2)
    scored = {"fit (all)": _metrics(model, X, err)}
    if len(data) == 2:
        for a, b in ((0, 1), (1, 0)):
            m = fit_logistic(data[a][0], data[a][1] < HIT_THRESHOLD_DEG, features, l2=l2)
            scored[f"fit {Path(reports[a]).parent.name} -> {Path(reports[b]).parent.name}"] = _metrics(m, *data[b])
    return model, scored


def _metrics(model, X, err) -> dict:
    conf = [model.probability(dict(zip(model.features, x))) for x in X]
    m = confidence_metrics(conf, err)
    return {k: m[k] for k in ("confidence_auroc", "ece", "acc_pi6_at_coverage", "mean_confidence", "confidence_n")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", help="report.json of refined validation runs")
    ap.add_argument("--weights", default="pfs-mv-default")
    ap.add_argument("--l2", type=float, default=1.0)
    ap.add_argument("--write", action="store_true", help="write the calibration beside the weights")
    a = ap.parse_args()
    refined, r_scores = fit_and_score(a.reports, REFINED_FEATURES, a.l2)
    network, n_scores = fit_and_score(a.reports, NETWORK_FEATURES, a.l2)
    out = {"refined": {"coef": dict(zip(refined.features, np.round(refined.coef, 3).tolist())), **r_scores},
           "network": {"coef": dict(zip(network.features, np.round(network.coef, 3).tolist())), **n_scores}}
    print(json.dumps(out, indent=1))
    if a.write:
        from pfs_cli.weights import resolve_weights, save_calibration

        prov = {"fit": "logistic regression (Newton, L2 %g on standardised features), hit = error < %g deg"
                       % (a.l2, HIT_THRESHOLD_DEG),
                "reports": a.reports,
                "command": "python benchmarks/fit_confidence.py " + " ".join(sys.argv[1:])}
        path = save_calibration(Calibration(refined, network, prov), resolve_weights(a.weights),
                                metrics={"validation": out})
        print(f"wrote {path}")


if __name__ == "__main__":
    main()

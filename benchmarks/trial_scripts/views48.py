"""Session 17: the network alone (no refinement) of a weights file, with sets of shape-shift test-time passes,
on the validation sets:
    views48.py WEIGHTS.json /work/cache/pfs/valset-w /work/cache/pfs/valset-w2 [--variants default8,s15x4]
"""
import argparse
import json

from pfs_cli.synthetic_eval import evaluate_synthetic
from pfs_cli.weights import load_weights

V = {
    "default8": [(s, f) for f in (False, True) for s in (0, 15, 30, 45)],
    "s15x4": [(s, f) for f in (False, True) for s in (0, 15)],
    "s30x4": [(s, f) for f in (False, True) for s in (0, 30)],
    "none1": [(0, False)],
}
ap = argparse.ArgumentParser()
ap.add_argument("weights")
ap.add_argument("sets", nargs="+")
ap.add_argument("--variants", default="default8,s15x4")
a = ap.parse_args()
model = load_weights(a.weights).model
for sd in a.sets:
    for name in a.variants.split(","):
        r = evaluate_synthetic(model, sd, tta=V[name])
        hits = sum(1 for s in r["samples"] if s["err_deg"] < 30.0)
        print(json.dumps({"weights": a.weights, "set": sd.rstrip("/").split("/")[-1], "variant": name, "passes": len(V[name]),
                          "acc": round(r["overall"]["acc_pi6"], 2), "med": round(r["overall"]["median_err_deg"], 2),
                          "hits": hits, "s": round(r["seconds"], 1)}), flush=True)

"""Accuracy of test-time augmentation variants on a synthetic set, to pick the default on
VALIDATION meshes (not the novel test set):

    .venv/bin/python benchmarks/tta_variants.py WEIGHTS SET_DIR [--bf16]

SET_DIR: a set made by `pfs data build-testset ... --splits val` (the training validation meshes,
composed like the novel test set). Prints one JSON line per variant: transforms, Acc_pi/6, MedErr.
"""

import argparse
import json

from pfs_cli.evaluate.synthetic import evaluate_synthetic
from pfs_cli.weights import load_weights

VARIANTS = {
    "none": [(0, False)],
    "mirror": [(0, False), (0, True)],
    "shifts 0/30": [(0, False), (30, False)],
    "shifts 0/30 x mirror": [(s, f) for f in (False, True) for s in (0, 30)],
    "shifts 0/15/30/45": [(s, False) for s in (0, 15, 30, 45)],
    "shifts 0/15/30/45 x mirror (default)": [(s, f) for f in (False, True) for s in (0, 15, 30, 45)],
}

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("weights")
    ap.add_argument("set_dir")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated variant numbers (0-based) to run; default all")
    a = ap.parse_args()
    model = load_weights(a.weights).model
    picked = [int(i) for i in a.only.split(",") if i] or range(len(VARIANTS))
    for name, tr in [list(VARIANTS.items())[i] for i in picked]:
        r = evaluate_synthetic(model, a.set_dir, tta=tr, bf16=a.bf16)
        print(json.dumps({"variant": name, "passes": len(tr), "acc_pi6": round(r["overall"]["acc_pi6"], 2),
                          "median_err_deg": round(r["overall"]["median_err_deg"], 2), "n": r["overall"]["n"],
                          "seconds": round(r["seconds"], 1)}), flush=True)

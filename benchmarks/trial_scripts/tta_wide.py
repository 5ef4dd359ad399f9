"""Session 16: the network alone (no refinement) with wider shape-shift test-time passes, on the validation sets:
    tta_wide.py /work/cache/pfs/valset-w /work/cache/pfs/valset-w2
(As run, it also printed a "hits" field that was always null; that line is dropped here.)
"""
import json, sys
from pfs_cli.synthetic_eval import evaluate_synthetic
from pfs_cli.weights import load_weights
V = {
 "default8": [(s, f) for f in (False, True) for s in (0, 15, 30, 45)],
 "pm45x14": [(s, f) for f in (False, True) for s in (-45, -30, -15, 0, 15, 30, 45)],
 "neg8": [(s, f) for f in (False, True) for s in (-45, -30, -15, 0)],
 "all24x48": [(s, f) for f in (False, True) for s in range(0, 360, 15)],
}
model = load_weights("pfs-mv-default").model
for sd in sys.argv[1:]:
    for name, tr in V.items():
        r = evaluate_synthetic(model, sd, tta=tr)
        print(json.dumps({"set": sd.split('/')[-1], "variant": name, "passes": len(tr), "acc": round(r["overall"]["acc_pi6"], 2),
              "med": round(r["overall"]["median_err_deg"], 2), "s": round(r["seconds"], 1)}), flush=True)

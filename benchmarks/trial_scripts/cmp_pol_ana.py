"""Session 11: errors before and after the comparator's polish (cmp_polish.py records) on both validation sets."""
import glob
import json
import sys

import numpy as np

for tag in sys.argv[1:]:
    allb, alle = [], []
    for s in ("w", "w2"):
        R = [json.loads(line) for f in glob.glob(f"/work/cache/pfs/s11/pol_{tag}_{s}[._]*jsonl") for line in open(f)]
        b = np.array([r["err_before"] for r in R]); e = np.array([r["err"] for r in R])
        allb += list(b); alle += list(e)
        print(tag, s, len(R), f"before {100 * np.mean(b < 30):.1f}% / {np.median(b):.2f}",
              f"after {100 * np.mean(e < 30):.1f}% / {np.median(e):.2f}",
              f"hits' mean before/after {b[b < 30].mean():.2f} / {e[b < 30].mean():.2f}")
    b, e = np.array(allb), np.array(alle)
    print(tag, "both", len(b), f"before {100 * np.mean(b < 30):.1f}% / {np.median(b):.2f}",
          f"after {100 * np.mean(e < 30):.1f}% / {np.median(e):.2f}")

"""Session 17: hits and median error per prior weight of polish_prior.py's records, on both validation sets."""
import json

import numpy as np

res = {}
for k in ("w", "w2"):
    rows = [json.loads(line) for line in open(f"/work/cache/pfs/s17/pp_{k}.jsonl")]
    for j, row in enumerate(rows[0]["rows"]):
        e = np.array([r["rows"][j]["err"] for r in rows])
        res.setdefault(row["w"], {})[k] = (int((e < 30).sum()), round(float(np.median(e)), 2))
    e0 = np.array([r["rows"][0]["err0"] for r in rows])
    print(k, "before the polish:", int((e0 < 30).sum()), round(float(np.median(e0)), 2))
for w, v in res.items():
    print(w, v, sum(h for h, _ in v.values()))

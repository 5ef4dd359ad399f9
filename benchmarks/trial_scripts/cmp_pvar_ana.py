"""Session 15: the analysis of cmp_polish_var.py --variants records on both validation sets (paths as run)."""
import json, numpy as np
sets = {k: [json.loads(l) for l in open(f"/work/cache/pfs/s15/pv_{k}.jsonl")] for k in ("w", "w2")}
vs = [s["variant"] for s in sets["w"][0]["starts"]]
for j, v in enumerate(vs):
    tot = 0; out = []
    for k, recs in sets.items():
        e = np.array([r["starts"][j]["err"] for r in recs]); tot += (e < 30).sum()
        ren = np.median([r["starts"][j]["renders"] for r in recs])
        out.append(f"{k}: {100*(e<30).mean():.1f}/{np.median(e):.2f} (n={len(e)}, renders {ren:.0f})")
    print(f"{v:28s}", *out, "hits", tot)

"""Session 15: the analysis of cmp_polish_var.py --distances 2.5,3.5,5 records on both validation sets (paths as run)."""
import json, numpy as np, sys
tag = sys.argv[1] if len(sys.argv) > 1 else "cd"
sets = {k: [json.loads(l) for l in open(f"/work/cache/pfs/s15/{tag}_{k}.jsonl")] for k in ("w", "w2")}
ds = [s["d"] for s in sets["w"][0]["starts"]]
def show(name, pick):
    tot = 0; out = []
    for k, recs in sets.items():
        e = np.array([pick(r["starts"])["err"] for r in recs]); tot += (e < 30).sum()
        out.append(f"{k}: {100*(e<30).mean():.1f}/{np.median(e):.2f} n={len(e)}")
    print(f"{name:28s}", *out, "hits", tot)
for j, d in enumerate(ds):
    show(f"fixed d={d}", lambda st, j=j: st[j])
show("d by c0 (before polish)", lambda st: max(st, key=lambda s: s["c0"]))
show("d by c (after polish)", lambda st: max(st, key=lambda s: s["c"]))
show("oracle d", lambda st: min(st, key=lambda s: s["err"]))
for k, recs in sets.items():
    print(k, "chosen d by c:", np.bincount([int(np.argmax([s["c"] for s in r["starts"]])) for r in recs], minlength=len(ds)))

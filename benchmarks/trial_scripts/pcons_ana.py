"""Session 15: the analysis of pcons.py's records on both validation sets (paths as run)."""
import json, numpy as np, sys
sets = {k: [json.loads(l) for l in open(f"/work/cache/pfs/s15/pc_{k}.jsonl")] for k in ("w", "w2")}
def run(feat, w, pw=0.015):
    res = {}
    for k, recs in sets.items():
        errs = []
        for r in recs:
            s = [st["score"] + pw * st["lp0"] + w * feat(st) for st in r["starts"]]
            errs.append(r["starts"][int(np.argmax(s))]["err0"])
        e = np.array(errs); res[k] = ((e < 30).sum(), np.median(e))
    return res
feats = {
 "log ov sum": lambda st: sum(np.log(np.array(st["ov"]) + 1e-6)),
 "log ov az": lambda st: np.log(st["ov"][0] + 1e-6),
 "ov az": lambda st: st["ov"][0],
 "self sum": lambda st: sum(st["self"]),
 "self az": lambda st: st["self"][0],
}
print("base", run(lambda st: 0, 0))
print("oracle", {k: sum(min(s["err0"] for s in r["starts"]) < 30 for r in v) for k, v in sets.items()})
for n, f in feats.items():
    for w in (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.3, 1.0):
        r = run(f, w); print(f"{n:12s} {w:6.3f}", r, r["w"][0] + r["w2"][0])
    r = run(f, 1.0, 0.0); print(f"{n:12s} alone", r, r["w"][0] + r["w2"][0])

import json, sys, numpy as np
sys.path.insert(0, "/work/main")
from pfs_cli.pose import angle_to_bin
sets = [("../valset-w/net.npz", "rs_w.json"), ("../valset-w2/net.npz", "rs_w2.json")]
def logp(net, i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
data = []
for npz, f in sets:
    net = dict(np.load(npz)); rs = json.load(open(f))
    for r in rs:
        r["lp"] = [logp(net, r["i"], v) for v in r["vp"]]
    data.append(rs)
keys = [k for k in data[0][0] if k.startswith("s1") or k == "score"]
def evaluate(fn, ns=3):
    out = []
    for rs in data:
        E = np.array([r["err"][int(np.argmax(fn(r)[:ns]))] for r in rs])
        out.append((100 * np.mean(E < 30), np.median(E)))
    allE = None
    return out
print("oracle3", [ (100*np.mean([min(r["err"][:3])<30 for r in rs])) for rs in data])
for k in keys:
    best = []
    for lam in (0, 0.01, 0.015, 0.02, 0.03, 0.05):
        res = evaluate(lambda r: np.array(r[k]) + lam * np.array(r["lp"]))
        best.append(f"{lam}:{res[0][0]:.1f}/{res[1][0]:.1f}")
    print(f"{k:14s}", " ".join(best))

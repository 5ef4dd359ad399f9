import json, sys, glob, numpy as np
sys.path.insert(0, "/work/main")
from pfs_cli.pose import angle_to_bin, Viewpoint, viewpoint_to_rotation, geodesic_error_deg
def sep_ok(e, S):
    Re = viewpoint_to_rotation(Viewpoint(*e["start"]))
    return all(geodesic_error_deg(Re, viewpoint_to_rotation(Viewpoint(*s["start"]))) > 25 for s in S)
sets = [("valset-w", "../s9/val_a2_s*.jsonl", "el_w.jsonl"), ("valset-w2", "../s9/val2_a2_s*.jsonl", "el_w2*.jsonl")]
for tset, pat, epat in sets:
    net = dict(np.load(f"../{tset}/net.npz"))
    base = {r["i"]: r for f in glob.glob(pat) for l in open(f) for r in [json.loads(l)]}
    el = {r["i"]: r for f in glob.glob(epat) for l in open(f) for r in [json.loads(l)]}
    ids = sorted(set(base) & set(el))
    if not ids: continue
    def logp(i, vp):
        return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
    print(tset, len(ids))
    for name, pick in (("3 starts", lambda b, e: b[:3]), ("3 + el-mirror", lambda b, e: b[:3] + e[:1]),
                       ("3 + both", lambda b, e: b[:3] + e[:2]), ("2 + el-mirror", lambda b, e: b[:2] + e[:1]),
                       ("3 + el sep25", lambda b, e: b[:3] + [x for x in e[:1] if sep_ok(x, b[:3])]),
                       ("net+alt+el", lambda b, e: b[:1] + b[2:3] + e[:1])):
        for lam in (0.01, 0.015, 0.02):
            E = []; orc = []
            for i in ids:
                S = pick(base[i]["starts"], el[i]["starts"])
                tot = [s["score"] + lam * logp(i, s["vp"]) for s in S]
                E.append(S[int(np.argmax(tot))]["err"]); orc.append(min(s["err"] for s in S))
            E = np.array(E)
            print(f"  {name:14s} lam {lam}: {100*np.mean(E<30):.1f} / {np.median(E):.1f}  oracle {100*np.mean(np.array(orc)<30):.1f}")

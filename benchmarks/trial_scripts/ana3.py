import json, sys, glob, numpy as np
sys.path.insert(0, "/work/main")
from pfs_cli.pose import angle_to_bin
sets = [("../valset-w/net.npz", "val_a2_s*.jsonl"), ("../valset-w2/net.npz", "val2_a2_s*.jsonl")]
def logp(net, i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
for ns in (2, 3, 4):
    for lam in (0.0, 0.0075, 0.01, 0.0125, 0.015, 0.02, 0.025, 0.03):
        allE = []; per = []
        for npz, pat in sets:
            net = dict(np.load(npz)); recs = [json.loads(l) for f in glob.glob(pat) for l in open(f)]
            E = []
            for r in recs:
                S = r["starts"][:ns]; tot = [s["score"] + lam * logp(net, r["i"], s["vp"]) for s in S]
                E.append(S[int(np.argmax(tot))]["err"])
            per.append(f"{100*np.mean(np.array(E)<30):.1f}/{np.median(E):.1f}"); allE += E
        allE = np.array(allE)
        print(ns, lam, per, f"all {100*np.mean(allE<30):.1f}% / {np.median(allE):.1f}")

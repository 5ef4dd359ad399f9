"""Session 11: choose among the recorded starts (exp.py ref) by score + lam * log p on both validation sets.

  cmp_ana.py PATTERN_VALSET_W PATTERN_VALSET_W2 [--starts 3]
"""
import argparse
import glob
import json
import sys

import numpy as np

sys.path.insert(0, "/work/main")
from pfs_cli.pose import angle_to_bin  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("pat1"); ap.add_argument("pat2"); ap.add_argument("--starts", type=int, default=3)
a = ap.parse_args()
sets = [("/work/cache/pfs/valset-w/net.npz", a.pat1), ("/work/cache/pfs/valset-w2/net.npz", a.pat2)]


def logp(net, i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6)
               for k, v in zip(("azimuth", "elevation", "inplane"), vp))


for lam in (0.0, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05):
    allE, per = [], []
    for npz, pat in sets:
        net = dict(np.load(npz))
        recs = [json.loads(line) for f in sorted(glob.glob(pat)) for line in open(f)]
        E = []
        for r in recs:
            S = r["starts"][:a.starts]
            tot = [s["score"] + lam * logp(net, r["i"], s["vp"]) for s in S]
            E.append(S[int(np.argmax(tot))]["err"])
        per.append(f"n={len(E)} {100 * np.mean(np.array(E) < 30):.1f}% / {np.median(E):.1f}")
        allE += E
    allE = np.array(allE)
    print(lam, per, f"all {100 * np.mean(allE < 30):.1f}% / {np.median(allE):.1f}")

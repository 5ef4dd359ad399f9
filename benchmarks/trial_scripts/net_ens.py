"""Session 15: the mean of two networks' bin probabilities (no refinement), from their recorded outputs.

The shipped network's (TESTSET/net.npz, exp.py net) and run 16b's (exp.py net --weights), on both validation
sets: per angle the bin of the summed probabilities; its angle the (circular) mean of the networks whose own
top bin it is, else the bin's centre. Paths as run.
"""
import sys

import numpy as np

sys.path.insert(0, '/work/main')
from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation  # noqa: E402

for s, n16 in [("valset-w", "s14/net16b_w.npz"), ("valset-w2", "s14/net16b_w2.npz")]:
    A = dict(np.load(f"/work/cache/pfs/{s}/net.npz")); B = dict(np.load(f"/work/cache/pfs/{n16}"))
    gt = np.load(f"/work/cache/pfs/{s}/testset.npz")["angles_deg"]

    def err(ang):
        return np.array([geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*map(float, a))),
                                            viewpoint_to_rotation(Viewpoint(*map(float, g)))) for a, g in zip(ang, gt)])
    ang = []
    for i in range(len(gt)):
        row = []
        for c, k in enumerate(("azimuth", "elevation", "inplane")):
            b = int(np.argmax(A["p_" + k][i] + B["p_" + k][i]))
            ca = [X["angles"][i, c] for X in (A, B) if int(np.argmax(X["p_" + k][i])) == b]
            if ca and k == "elevation":
                v = np.mean(ca)
            elif ca:
                r = np.deg2rad(ca); v = np.rad2deg(np.arctan2(np.sin(r).mean(), np.cos(r).mean()))
            else:
                v = {"azimuth": 0, "elevation": -90, "inplane": -180}[k] + (b + 0.5) * 15
            row.append(v)
        ang.append(row)
    eA, eB, eE = err(A["angles"]), err(B["angles"]), err(np.array(ang))
    for nm, e in [("11b", eA), ("16b", eB), ("mean", eE)]:
        print(s, nm, (e < 30).sum(), len(e), np.median(e).round(2))
    print(s, "both hit", ((eA < 30) & (eB < 30)).sum(), "either", ((eA < 30) | (eB < 30)).sum())

import json, sys, glob, numpy as np
sys.path.insert(0, "/work/main")
from pfs_cli.pose import angle_to_bin, Viewpoint, viewpoint_to_rotation, geodesic_error_deg
sets = [("valset-w", "../s9/val_a2_s*.jsonl"), ("valset-w2", "../s9/val2_a2_s*.jsonl")]
D = []
for tset, pat in sets:
    net = dict(np.load(f"../{tset}/net.npz"))
    recs = sorted([json.loads(l) for f in glob.glob(pat) for l in open(f)], key=lambda r: r["i"])
    rows = []
    for r in recs:
        i = r["i"]; S = r["starts"][:3]
        Rn = viewpoint_to_rotation(Viewpoint(*map(float, net["angles"][i])))
        feats = []
        for k, s in enumerate(S):
            lp = sum(np.log(net[f"p_{a}"][i][int(angle_to_bin(a, v)[0])] + 1e-6) for a, v in zip(("azimuth", "elevation", "inplane"), s["vp"]))
            dn = geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*s["vp"])), Rn)
            feats.append([s["score"], lp, s["score"] - s["start_score"], float(k == 1), float(k == 2), dn / 180.0,
                          s["start_score"]])
        rows.append((np.array(feats), np.array([s["err"] for s in S])))
    D.append(rows)
def acc(rows, w):
    E = np.array([e[int(np.argmax(f @ w))] for f, e in rows]); return 100 * np.mean(E < 30), np.median(E)
def fit(rows, l2=1.0, it=3000, lr=0.5):
    # listwise softmax: maximise prob of the lowest-error candidate among those under 30 deg
    X, Y = [], []
    for f, e in rows:
        if (e < 30).any() and not (e < 30).all():
            X.append(f); Y.append((e < 30).astype(float) / (e < 30).sum())
    mu = np.concatenate([x for x in X]).std(0) + 1e-9
    w = np.zeros(X[0].shape[1])
    for _ in range(it):
        g = np.zeros_like(w)
        for f, y in zip(X, Y):
            z = (f / mu) @ w; p = np.exp(z - z.max()); p /= p.sum()
            g += (f / mu).T @ (p - y)
        w -= lr * (g / len(X) + l2 * w / len(X))
    return w / mu
base = np.array([1, 0.015, 0, 0, 0, 0, 0])
for k in range(2):
    print("base", sets[k][0], acc(D[k], base))
for l2 in (0.1, 1.0, 10.0):
    for k in range(2):
        w = fit(D[1 - k], l2)
        print(l2, "train", sets[1-k][0], "test", sets[k][0], acc(D[k], w), "w", np.round(w / w[0], 4))

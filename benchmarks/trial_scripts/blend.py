import json, sys, numpy as np
sys.path.insert(0, "/work/main")
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation, geodesic_error_deg, angle_to_bin
def slerp(Ra, Rb, t):
    # rotation from Ra toward Rb by fraction t
    D = Rb @ Ra.T
    ang = np.arccos(np.clip((np.trace(D) - 1) / 2, -1, 1))
    if ang < 1e-9: return Ra
    w = np.array([D[2,1]-D[1,2], D[0,2]-D[2,0], D[1,0]-D[0,1]]) / (2*np.sin(ang))
    K = np.array([[0,-w[2],w[1]],[w[2],0,-w[0]],[-w[1],w[0],0]]); a = t*ang
    return (np.eye(3) + np.sin(a)*K + (1-np.cos(a))*K@K) @ Ra
for tset, rsf in (("valset-w", "rs_w.json"), ("valset-w2", "rs_w2.json")):
    net = dict(np.load(f"../{tset}/net.npz")); ts = dict(np.load(f"../{tset}/testset.npz"))
    rs = json.load(open(rsf))
    def logp(i, vp):
        return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
    res = {t: [] for t in (0, 0.25, 0.5)}
    for r in rs:
        i = r["i"]; n = min(3, len(r["score"]))
        k = int(np.argmax([r["score"][j] + 0.015 * logp(i, r["vp"][j]) for j in range(n)]))
        Rr = viewpoint_to_rotation(Viewpoint(*r["vp"][k])); Rn = viewpoint_to_rotation(Viewpoint(*map(float, net["angles"][i])))
        Rg = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
        close = geodesic_error_deg(Rr, Rn) < 20
        for t in res:
            res[t].append(geodesic_error_deg(slerp(Rr, Rn, t) if close else Rr, Rg))
    for t, E in res.items():
        E = np.array(E); print(tset, t, f"{100*np.mean(E<30):.1f} / {np.median(E):.2f}")

"""Session 15: the default rule's choice of the recorded searches, polished at other distances and schedules.

From session 9's recorded searches (exp.py ref), the default rule's choice (3 starts, match score + 0.015 x log p)
is polished by the shipped comparator (as cmp_choose.py --chosen) once per camera distance of --distances
(radii) and step schedule of --variants: 'STEPS[:grid]', the comparator's climb at those step sizes (deg), the
first over the 26 grid moves if ':grid' (else the 6 single-axis moves). Records per (distance, schedule) the
comparator's score before and after the polish, its renders and the error, so that rules that pick the
distance, and the schedules, can be compared offline (cmp_dist_ana.py, cmp_pvar_ana.py).

  cmp_polish_var.py TESTSET 'RECORDS*.jsonl' OUT.jsonl --distances 2.5,3.5,5             (the distance trial)
  cmp_polish_var.py TESTSET 'RECORDS*.jsonl' OUT.jsonl --variants '5,2.5,1.25;15,10,5,2.5,1.25;...'
"""
import argparse
import glob
import json
from pathlib import Path

import numpy as np
import torch

ap = argparse.ArgumentParser()
ap.add_argument("testset"); ap.add_argument("records"); ap.add_argument("out")
ap.add_argument("--weights", default="pfs-mv-default")
ap.add_argument("--net", default="", help="the network outputs (exp.py net); default TESTSET/net.npz")
ap.add_argument("--distances", default="3.5")
ap.add_argument("--variants", default="5,2.5,1.25")
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(1)

from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.pose import Viewpoint, angle_to_bin, geodesic_error_deg, rotation_to_viewpoint, viewpoint_to_rotation  # noqa: E402
from pfs_cli.refine import RefineConfig, Refiner  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402
from pfs_cli.weights import load_weights  # noqa: E402

tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(a.net or tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
lw = load_weights(a.weights)
model = lw.model.eval()
comparator = lw.comparator.eval()
cfg = RefineConfig()
R = Refiner(model, Renderer(), cfg, comparator=comparator)


def logp(i, vp):
    return float(sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6)
                     for k, v in zip(("azimuth", "elevation", "inplane"), vp)))


recs = sorted((json.loads(line) for f in glob.glob(a.records) for line in open(f)), key=lambda r: r["i"])
done = set()
if Path(a.out).exists():
    done = {json.loads(line)["i"] for line in open(a.out)}
out = open(a.out, "a")
mesh_id = None
for r in recs:
    i = r["i"]
    if i % a.nshards != a.shard or i in done:
        continue
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    q = R.features(img[None], True)[0]
    n_renders = [0]

    def scorer(d):
        def score(rots):
            n_renders[0] += len(rots)
            return (R.features(R.render_crops(mesh, rots, d), True) @ q).numpy()
        return score

    gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    s = max(r["starts"][:3], key=lambda s: s["score"] + 0.015 * logp(i, s["vp"]))  # the default rule's choice
    R0 = viewpoint_to_rotation(Viewpoint(*s["vp"]))
    rows = []
    for d in [float(x) for x in a.distances.split(",")]:
        score = scorer(d)
        c0 = float(score([R0])[0])
        for var in a.variants.split(";"):
            steps, _, grid = var.partition(":")
            n_renders[0] = 0
            Rp, cp = R._climb(R0, c0, score, tuple(float(x) for x in steps.split(",")), grid_first=grid == "grid")
            v = rotation_to_viewpoint(Rp)
            vp = [v.azimuth_deg, v.elevation_deg, v.inplane_deg]
            rows.append({"d": d, "variant": var, "renders": n_renders[0], "score": s["score"], "err0": s["err"],
                         "lp0": logp(i, s["vp"]), "c0": c0, "c": cp, "err": geodesic_error_deg(Rp, gt),
                         "lp": logp(i, vp), "vp": vp})
    out.write(json.dumps({"i": i, "starts": rows}) + "\n")
    out.flush()

"""Session 17: the default rule's choice of session 9's searches, polished by the shipped comparator with the
network's belief in the climb: the climb maximises  comparator score + w x log p~(viewpoint),  where p~ is the
network's bin probabilities interpolated linearly between bin centres (a smooth belief; the choice rule's log p
is constant over each 15-deg bin). w = 0 is the shipped polish.
    polish_prior.py TESTSET 'RECORDS*.jsonl' OUT.jsonl --weights-list 0,0.0005,0.001,0.002,0.005
"""
import argparse
import glob
import json
from pathlib import Path

import numpy as np
import torch

from pfs_cli.mesh import load_mesh
from pfs_cli.pose import ANGLE_RANGES, Viewpoint, angle_to_bin, geodesic_error_deg, rotation_to_viewpoint, viewpoint_to_rotation
from pfs_cli.refine import RefineConfig, Refiner
from pfs_cli.render import Renderer
from pfs_cli.weights import load_weights

ap = argparse.ArgumentParser()
ap.add_argument("testset")
ap.add_argument("records")
ap.add_argument("out")
ap.add_argument("--weights-list", default="0,0.0005,0.001,0.002,0.005")
a = ap.parse_args()
torch.set_num_threads(1)
tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz"))
net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
lw = load_weights("pfs-mv-default")
R = Refiner(lw.model.eval(), Renderer(), RefineConfig(), comparator=lw.comparator.eval())
NAMES = ("azimuth", "elevation", "inplane")


def logp(i, vp):  # the choice rule's piecewise-constant belief
    return float(sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(NAMES, vp)))


def logp_smooth(i, vp):
    total = 0.0
    for k, v in zip(NAMES, vp):
        p = net[f"p_{k}"][i]
        low, span, periodic = ANGLE_RANGES[k]
        nb = len(p)
        pos = ((v - low) % span if periodic else np.clip(v - low, 0.0, span)) / (span / nb) - 0.5
        b0 = int(np.floor(pos))
        t = pos - b0
        if periodic:
            q = (1 - t) * p[b0 % nb] + t * p[(b0 + 1) % nb]
        else:
            q = (1 - t) * p[min(max(b0, 0), nb - 1)] + t * p[min(max(b0 + 1, 0), nb - 1)]
        total += float(np.log(q + 1e-6))
    return total


def vp_list(rot):
    v = rotation_to_viewpoint(rot)
    return [v.azimuth_deg, v.elevation_deg, v.inplane_deg]


recs = sorted((json.loads(line) for f in glob.glob(a.records) for line in open(f)), key=lambda r: r["i"])
out = open(a.out, "w")
mesh_id = None
for r in recs:
    i = r["i"]
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close()
        mesh, mesh_id = load_mesh(entries[mid]["path"], up=entries[mid]["up"]), mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    q = R.features(img[None], True)[0]
    gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    s = max(r["starts"][:3], key=lambda s: s["score"] + 0.015 * logp(i, s["vp"]))  # the default rule's choice
    R0 = viewpoint_to_rotation(Viewpoint(*s["vp"]))
    rows = []
    for w in [float(x) for x in a.weights_list.split(",")]:
        def score(rots, w=w):  # noqa: B023 - called within this iteration only
            c = (R.features(R.render_crops(mesh, rots, 3.5), True) @ q).numpy()  # noqa: B023
            if w == 0:
                return c
            return c + w * np.array([logp_smooth(i, vp_list(x)) for x in rots])  # noqa: B023
        Rp, _ = R._climb(R0, float(score([R0])[0]), score, RefineConfig().polish_steps_deg, grid_first=False)
        rows.append({"w": w, "err0": s["err"], "err": geodesic_error_deg(Rp, gt)})
    out.write(json.dumps({"i": i, "rows": rows}) + "\n")
    out.flush()

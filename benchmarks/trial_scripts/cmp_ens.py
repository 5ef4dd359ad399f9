"""Session 14: the default rule's choice of session 9's recorded searches, polished with the MEAN score of
several comparators (an ensemble), to average out the noise the polish climbs into (outside the repo).

Like cmp_choose.py --chosen (3 starts, match score + 0.015 log p, then the package's polish climb), except
that the polish scores each render by the mean of the comparators' cosines with the query.

  cmp_ens.py TESTSET 'RECORDS*.jsonl' OUT.jsonl W1.pt W2.pt [...] [--shard k --nshards n]
      (each W is a weight file whose manifest names a comparator; the networks must be the same)
"""
import argparse
import glob
import json
from pathlib import Path

import numpy as np
import torch

ap = argparse.ArgumentParser()
ap.add_argument("testset"); ap.add_argument("records"); ap.add_argument("out"); ap.add_argument("weights", nargs="+")
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(1)

from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.pose import Viewpoint, angle_to_bin, geodesic_error_deg, rotation_to_viewpoint, viewpoint_to_rotation  # noqa: E402
from pfs_cli.refine import RefineConfig, Refiner  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402
from pfs_cli.weights import load_weights  # noqa: E402

tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
loaded = [load_weights(w) for w in a.weights]
assert len({lw.manifest["sha256"] for lw in loaded}) == 1, "the comparators must sit beside the same network"
model = loaded[0].model.eval()
cfg = RefineConfig()
renderer = Renderer()
refiners = [Refiner(model, renderer, cfg, comparator=lw.comparator.eval()) for lw in loaded]
R = refiners[0]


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
        renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    qs = [rf.features(img[None], True)[0] for rf in refiners]

    def score(rots):
        crops = R.render_crops(mesh, rots, cfg.distance_radii)
        return np.mean([(rf.features(crops, True) @ q).numpy() for rf, q in zip(refiners, qs)], axis=0)

    gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    s = max(r["starts"][:3], key=lambda s: s["score"] + 0.015 * logp(i, s["vp"]))
    R0 = viewpoint_to_rotation(Viewpoint(*s["vp"]))
    c0 = float(score([R0])[0])
    Rp, cp = R._climb(R0, c0, score, cfg.polish_steps_deg, grid_first=False)
    v = rotation_to_viewpoint(Rp)
    vp = [v.azimuth_deg, v.elevation_deg, v.inplane_deg]
    out.write(json.dumps({"i": i, "starts": [{"score": s["score"], "err0": s["err"], "c0": c0, "c": cp,
                                              "err": geodesic_error_deg(Rp, gt), "vp": vp}]}) + "\n")
    out.flush()

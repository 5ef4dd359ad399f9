"""Session 17: each start's result of session 9's searches (up to 3 starts) re-rendered at several distances and
scored with the match features, for the choice among the starts (choice_dist_ana.py):
    choice_dist.py TESTSET 'RECORDS*.jsonl' OUT.json [--distances 2.5,3.5,5]
"""
import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
from pfs_cli.refine import RefineConfig, Refiner
from pfs_cli.render import Renderer
from pfs_cli.weights import load_weights

ap = argparse.ArgumentParser()
ap.add_argument("testset")
ap.add_argument("pattern")
ap.add_argument("out")
ap.add_argument("--distances", default="2.5,3.5,5")
a = ap.parse_args()
torch.set_num_threads(1)
dists = [float(d) for d in a.distances.split(",")]
tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
R = Refiner(model, Renderer(), RefineConfig())
recs = sorted([json.loads(line) for f in glob.glob(a.pattern) for line in open(f)], key=lambda r: r["i"])
res, mesh_id, t0 = [], None, time.perf_counter()
for r in recs:
    i = r["i"]
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close()
        mesh, mesh_id = load_mesh(entries[mid]["path"], up=entries[mid]["up"]), mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    rots = [viewpoint_to_rotation(Viewpoint(*s["vp"])) for s in r["starts"][:3]]
    with torch.inference_mode():
        fq = R.features(img[None])[0]
        row = {"i": i, "score": [s["score"] for s in r["starts"][:3]]}
        for d in dists:
            row[f"d{d:g}"] = (R.features(R.render_crops(mesh, rots, d)) @ fq).tolist()
    res.append(row)
print(len(res), round(time.perf_counter() - t0, 1), file=sys.stderr)
json.dump(res, open(a.out, "w"))

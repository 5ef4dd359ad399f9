"""Session 11: polish the default search's choice with a comparator head (outside the repo).

From session 9's recorded searches (exp.py ref, 4 starts), the default rule (3 starts, score + 0.015 log p)
chooses a result; a greedy search with the finer steps (5, 2.5, 1.25 deg, single-axis moves) then climbs the
head's score from it. Records the error before and after.

  cmp_polish.py TESTSET 'RECORDS*.jsonl' HEAD.pt OUT.jsonl [--steps 5,2.5,1.25] [--shard k --nshards n]
"""
import argparse
import glob
import importlib.util
import json
from pathlib import Path

import numpy as np
import torch

ap = argparse.ArgumentParser()
ap.add_argument("testset"); ap.add_argument("records"); ap.add_argument("head"); ap.add_argument("out")
ap.add_argument("--steps", default="5,2.5,1.25"); ap.add_argument("--moves", type=int, default=5)
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(1)

from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.pose import Viewpoint, angle_to_bin, geodesic_error_deg, rotation_to_viewpoint, viewpoint_to_rotation  # noqa: E402
from pfs_cli.refine import _AXIS_MOVES, RefineConfig, Refiner, move  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402
from pfs_cli.weights import load_weights  # noqa: E402

spec = importlib.util.spec_from_file_location("cmp_head", str(Path(__file__).with_name("cmp_head.py")))
cmp_head = importlib.util.module_from_spec(spec); spec.loader.exec_module(cmp_head)
tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
R = Refiner(model, Renderer(), RefineConfig())
comparator = cmp_head.load_comparator(a.head, model)
steps = [float(s) for s in a.steps.split(",")]


def logp(i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6)
               for k, v in zip(("azimuth", "elevation", "inplane"), vp))


recs = sorted((json.loads(line) for f in glob.glob(a.records) for line in open(f)), key=lambda r: r["i"])
out = open(a.out, "a")
mesh_id = None
for r in recs:
    i = r["i"]
    if i % a.nshards != a.shard:
        continue
    S = r["starts"][:3]
    c = S[int(np.argmax([s["score"] + 0.015 * logp(i, s["vp"]) for s in S]))]
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    with torch.inference_mode():
        q = comparator(img[None])[0]

    def score(rots):
        with torch.inference_mode():
            return (comparator(R.render_crops(mesh, rots, 3.5)) @ q).numpy()

    cur = viewpoint_to_rotation(Viewpoint(*c["vp"]))
    cs = float(score([cur])[0])
    for st in steps:
        for _ in range(a.moves):
            cands = [move(cur, m, st) for m in _AXIS_MOVES]
            sc = score(cands)
            j = int(np.argmax(sc))
            if sc[j] <= cs:
                break
            cur, cs = cands[j], float(sc[j])
    gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    v = rotation_to_viewpoint(cur)
    out.write(json.dumps({"i": i, "err_before": c["err"], "err": geodesic_error_deg(cur, gt),
                          "vp": [v.azimuth_deg, v.elevation_deg, v.inplane_deg]}) + "\n")
    out.flush()

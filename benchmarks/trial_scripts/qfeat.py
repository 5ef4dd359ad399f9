"""Session 13 trial: a second cue for the choice among the starts, the pose network's own image encoder.

Each of the first three starts' results of session 9's recorded searches (valset-w / valset-w2) is rendered
grey as the search renders it (Refiner.render_crops), and the cosine of the pose network's image feature
(encode_image: the ResNet query encoder the head reads) of that render with the query crop's is recorded,
beside the search's match score and the network's log p, so that rules can be compared offline.

  qfeat.py TESTSET 'RECORDS*.jsonl' OUT.jsonl
"""
import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.pose import Viewpoint, angle_to_bin, viewpoint_to_rotation  # noqa: E402
from pfs_cli.refine import RefineConfig, Refiner  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402
from pfs_cli.weights import load_weights  # noqa: E402

tdir, pat, out_path = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
cfg = RefineConfig()
R = Refiner(model, Renderer(), cfg)


def logp(i, vp):
    return float(sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6)
                     for k, v in zip(("azimuth", "elevation", "inplane"), vp)))


def feat(x):
    with torch.inference_mode():
        return torch.nn.functional.normalize(model.encode_image(x).float(), dim=1)


recs = sorted((json.loads(line) for f in glob.glob(pat) for line in open(f)), key=lambda r: r["i"])
out, mesh_id = open(out_path, "w"), None
for r in recs:
    i = r["i"]
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)[None]
    starts = r["starts"][:3]
    rots = [viewpoint_to_rotation(Viewpoint(*s["vp"])) for s in starts]
    crops = R.render_crops(mesh, rots, cfg.distance_radii)
    fq, fr = feat(img), feat(crops)
    fqm, frm = feat(img.flip(-1)), feat(crops.flip(-1))
    q = (fr @ fq[0]).tolist()
    qm = (frm @ fqm[0]).tolist()
    rows = [{"score": s["score"], "lp0": logp(i, s["vp"]), "err0": s["err"], "q": a, "qm": b}
            for s, a, b in zip(starts, q, qm)]
    out.write(json.dumps({"i": i, "starts": rows}) + "\n")
    out.flush()

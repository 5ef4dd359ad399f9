"""Session 15 trial: the pose network's own reading of each start's render, for the choice among the starts.

Each of the first three starts' results of session 9's recorded searches (valset-w / valset-w2) is rendered
grey as the search renders it (Refiner.render_crops), and the pose network (8 shape passes, as for the query)
reads it. Recorded per start: the overlap of the render's bin probabilities with the query's, per angle
(sum_b p_query(b) p_render(b)), the render's probability of its own bins, beside the match score and log p.

  pcons.py TESTSET 'RECORDS*.jsonl' OUT.jsonl
"""
import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
from pfs_cli.data.cache import load_cache_config  # noqa: E402
from pfs_cli.data.dataset import select_views  # noqa: E402
from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.model.decode import TTA_TRANSFORMS  # noqa: E402
from pfs_cli.pose import ANGLE_NAMES, Viewpoint, angle_to_bin, viewpoint_to_rotation  # noqa: E402
from pfs_cli.refine import RefineConfig, Refiner  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402
from pfs_cli.weights import load_weights  # noqa: E402

tdir, pat, out_path = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
mc = model.config
cc = load_cache_config(tdir / "cache")
cfg = RefineConfig()
R = Refiner(model, Renderer(), cfg)


def logp(i, vp):
    return float(sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6)
                     for k, v in zip(("azimuth", "elevation", "inplane"), vp)))


def shape_feats(it):
    with np.load(tdir / "cache" / "samples" / f"{ts['ids'][it]}.npz") as z:
        views = z["views"]
    fs = []
    for sh, fl in TTA_TRANSFORMS:
        v = select_views(views, cc.view_az_step_deg, cc.view_elevations_deg, mc.view_azimuths_deg,
                         mc.view_elevations_deg, int(round(sh / cc.view_az_step_deg)), fl)
        x = np.repeat(v[:, None], 3, axis=1).astype(np.float32) / 255.0
        with torch.inference_mode():
            fs.append(model.encode_shape(torch.as_tensor(x)[None])[0])
    return fs


recs = sorted((json.loads(line) for f in glob.glob(pat) for line in open(f)), key=lambda r: r["i"])
out, mesh_id = open(out_path, "w"), None
for r in recs:
    i = r["i"]
    it = int(ts["item"][i]); mid = str(ts["ids"][it])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
        sf = shape_feats(it)
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)[None]
    starts = r["starts"][:3]
    rots = [viewpoint_to_rotation(Viewpoint(*s["vp"])) for s in starts]
    crops = R.render_crops(mesh, rots, cfg.distance_radii)
    x = torch.cat([img, crops])
    with torch.inference_mode():
        o = model.forward_tta(x, [f[None].expand(len(x), -1) for f in sf], TTA_TRANSFORMS)
    p = {k: torch.softmax(o[f"{k}_logits"].float(), 1).numpy() for k in ANGLE_NAMES}
    rows = []
    for j, s in enumerate(starts):
        ov = [float(p[k][0] @ p[k][1 + j]) for k in ANGLE_NAMES]
        self_lp = [float(np.log(p[k][1 + j][int(angle_to_bin(k, v)[0])] + 1e-6)) for k, v in zip(ANGLE_NAMES, s["vp"])]
        rows.append({"score": s["score"], "lp0": logp(i, s["vp"]), "err0": s["err"], "ov": ov, "self": self_lp})
    qdiff = max(float(np.abs(p[k][0] - net[f"p_{k}"][i]).max()) for k in ANGLE_NAMES)  # the query's, as recorded
    out.write(json.dumps({"i": i, "qdiff": qdiff, "starts": rows}) + "\n")
    out.flush()

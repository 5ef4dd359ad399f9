"""Session 10: re-render each start's refined result (session 9 records) and score it with variant features."""
import json, sys, time, argparse, glob
from pathlib import Path
import numpy as np, torch
import torch.nn.functional as F
ap = argparse.ArgumentParser()
ap.add_argument("testset"); ap.add_argument("pattern"); ap.add_argument("out")
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(1)
from pfs_cli.weights import load_weights
from pfs_cli.refine import Refiner, RefineConfig
from pfs_cli.render import Renderer
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
from pfs_cli.model.efficientnet import signed_norm
tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
R = Refiner(model, Renderer(), RefineConfig())
me = model.match_encoder
recs = sorted([json.loads(l) for f in glob.glob(a.pattern) for l in open(f)], key=lambda r: r["i"])
recs = [r for k, r in enumerate(recs) if k % a.nshards == a.shard]

def variants(images):
    """dict name -> [N, D] unit features."""
    grey = (images * images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(-3, keepdim=True)
    out = {}
    with torch.inference_mode():
        for size in (112, 160):
            x = F.interpolate(grey, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
            h = signed_norm(x).expand(-1, 3, -1, -1)
            h = F.relu6(me.net._bn0(me.net._conv_stem(h)))
            for bi, blk in enumerate(me.net._blocks):
                h = blk(h)
                if bi in (4, 10, 14):
                    for g in ((4, 7) if bi < 14 else (2, 4, 7)):
                        if g > h.shape[-1] and bi == 14: continue
                        f = F.adaptive_avg_pool2d(h, g).flatten(1)
                        out[f"s{size}_b{bi}_g{g}"] = F.normalize(f.float(), dim=1)
                    if bi == 14:
                        f = F.adaptive_avg_pool2d(h, 4).flatten(1)
                        # centred features (subtract per-channel mean over cells)
                        hc = F.adaptive_avg_pool2d(h, 4); hc = hc - hc.mean((2, 3), keepdim=True)
                        out[f"s{size}_b{bi}_g4c"] = F.normalize(hc.flatten(1).float(), dim=1)
    return out

res = []
mesh_id = None
t0 = time.perf_counter()
for r in recs:
    i = r["i"]
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    rots = [viewpoint_to_rotation(Viewpoint(*s["vp"])) for s in r["starts"]]
    crops = R.render_crops(mesh, rots, 3.5)
    fv = variants(torch.cat([img[None], crops]))
    base = (R.features(crops) @ R.features(img[None])[0]).numpy()
    row = {"i": i, "base": base.tolist(), "score": [s["score"] for s in r["starts"]], "err": [s["err"] for s in r["starts"]],
           "vp": [s["vp"] for s in r["starts"]]}
    for k, f in fv.items():
        row[k] = (f[1:] @ f[0]).tolist()
    res.append(row)
print(len(res), time.perf_counter() - t0, file=sys.stderr)
json.dump(res, open(a.out, "w"))

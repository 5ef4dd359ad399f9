import json, sys, glob, argparse, numpy as np, torch
import torch.nn.functional as F
from pathlib import Path
ap = argparse.ArgumentParser(); ap.add_argument("testset"); ap.add_argument("rs"); ap.add_argument("npz"); ap.add_argument("out")
ap.add_argument("--variants", default="s112_b10_g7,s160_b14_g4,s112_b4_g7,base")
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(1)
sys.path.insert(0, "/work/main")
from pfs_cli.weights import load_weights
from pfs_cli.refine import Refiner, RefineConfig, move, _AXIS_MOVES
from pfs_cli.render import Renderer
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation, rotation_to_viewpoint, geodesic_error_deg, angle_to_bin
from pfs_cli.model.efficientnet import signed_norm
tdir = Path(a.testset)
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(a.npz))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
R = Refiner(model, Renderer(), RefineConfig()); me = model.match_encoder
def logp(i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
def feat(images, name):
    if name == "base":
        return R.features(images)
    size, b, g = name.split("_"); size = int(size[1:]); b = int(b[1:]); g = int(g[1:])
    grey = (images * images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(-3, keepdim=True)
    with torch.inference_mode():
        x = F.interpolate(grey, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        h = F.relu6(me.net._bn0(me.net._conv_stem(signed_norm(x).expand(-1, 3, -1, -1))))
        for bi, blk in enumerate(me.net._blocks):
            h = blk(h)
            if bi == b: break
        return F.normalize(F.adaptive_avg_pool2d(h, g).flatten(1).float(), dim=1)
rs = [r for k, r in enumerate(json.load(open(a.rs))) if k % a.nshards == a.shard]
out = []; mesh_id = None
for r in rs:
    i = r["i"]; mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    tot = [r["score"][k] + 0.015 * logp(i, r["vp"][k]) for k in range(min(3, len(r["score"])))]
    k = int(np.argmax(tot))
    Rg = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    R0 = viewpoint_to_rotation(Viewpoint(*r["vp"][k]))
    row = {"i": i, "err0": geodesic_error_deg(R0, Rg)}
    for name in a.variants.split(","):
        if name.startswith("avg"):
            q = R.features(img[None])[0]
            ds = {"avg3": (2.5, 3.5, 5.0), "avg2": (2.5, 5.0), "avg35": (3.5,)}[name]
            sc = lambda rots: np.mean([(R.features(R.render_crops(mesh, rots, d)) @ q).numpy() for d in ds], 0)
        else:
            q = feat(img[None], name)[0]
            sc = lambda rots: (feat(R.render_crops(mesh, rots, 3.5), name) @ q).numpy()
        cur, cs = R0, float(sc([R0])[0])
        for st in (5.0, 2.5, 1.25):
            for _ in range(5):
                c = [move(cur, m, st) for m in _AXIS_MOVES]; s = sc(c); j = int(np.argmax(s))
                if s[j] <= cs: break
                cur, cs = c[j], float(s[j])
        row[name] = geodesic_error_deg(cur, Rg)
    out.append(row)
json.dump(out, open(a.out, "w"))

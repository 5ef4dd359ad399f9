import json, sys, numpy as np, torch
from pathlib import Path
torch.set_num_threads(1)
sys.path.insert(0, "/work/main")
from pfs_cli.weights import load_weights
from pfs_cli.refine import Refiner, RefineConfig
from pfs_cli.render import Renderer
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation, angle_to_bin
tset = sys.argv[1]; rsf = sys.argv[2]; out = sys.argv[3]; shard, nsh = int(sys.argv[4]), int(sys.argv[5])
tdir = Path(f"/work/cache/pfs/{tset}")
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
Rf = {px: Refiner(model, Renderer(), RefineConfig(render_px=px)) for px in (128, 256)}
def logp(i, vp):
    return sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp))
rs = [r for k, r in enumerate(json.load(open(rsf))) if k % nsh == shard]
res = []; mesh_id = None
for r in rs:
    i = r["i"]; mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        for x in Rf.values(): x.renderer.close()
        mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    n = min(3, len(r["score"]))
    k = int(np.argmax([r["score"][j] + 0.015 * logp(i, r["vp"][j]) for j in range(n)]))
    rots = [viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))] + [viewpoint_to_rotation(Viewpoint(*v)) for v in r["vp"][:n]]
    row = {"i": i, "k": k, "err": r["err"][:n]}
    for px, R in Rf.items():
        q = R.features(img[None])[0]
        for d in (2.5, 3.5, 5.0):
            row[f"{px}_{d}"] = (R.features(R.render_crops(mesh, rots, d)) @ q).numpy().tolist()
    res.append(row)
json.dump(res, open(out, "w"))

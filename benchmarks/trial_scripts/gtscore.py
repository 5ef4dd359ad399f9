import json, sys, glob, numpy as np, torch
from pathlib import Path
torch.set_num_threads(1)
from pfs_cli.weights import load_weights
from pfs_cli.refine import Refiner, RefineConfig
from pfs_cli.render import Renderer
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
tdir = Path(sys.argv[1]); pat = sys.argv[2]; out = sys.argv[3]
ts = dict(np.load(tdir / "testset.npz"))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights("pfs-mv-default").model.eval()
R = Refiner(model, Renderer(), RefineConfig())
recs = sorted([json.loads(l) for f in glob.glob(pat) for l in open(f)], key=lambda r: r["i"])
res = []; mesh_id = None
for r in recs:
    i = r["i"]; mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    q = R.features(img[None])[0]
    Rg = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    row = {"i": i}
    for d in (2.5, 3.5, 5.0):
        row[f"gt_{d}"] = float((R.features(R.render_crops(mesh, [Rg], d)) @ q)[0])
    res.append(row)
json.dump(res, open(out, "w"))

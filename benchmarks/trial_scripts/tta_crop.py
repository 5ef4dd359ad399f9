"""Session 13 trial: does averaging the network over crop variants (zoom-in, shifts) of the query,
on top of the 8 shape passes, make the network's viewpoint better on the VALIDATION sets?

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/trial_scripts/tta_crop.py SET_DIR OUT.json

Network only (no refinement). Writes per variant Acc_pi/6, MedErr and the per-sample outputs'
top-1 errors, plus the averaged bin probabilities of each variant (npz beside OUT)."""

import json
import sys

import numpy as np
import torch
import torch.nn.functional as F

from pfs_cli.data.cache import load_cache_config
from pfs_cli.data.dataset import select_views
from pfs_cli.evaluate import acc_pi6, median_error
from pfs_cli.model import decode_viewpoints
from pfs_cli.model.decode import TTA_TRANSFORMS, average_outputs
from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation
from pfs_cli.weights import load_weights

set_dir, out_path = sys.argv[1], sys.argv[2]
torch.set_num_threads(1)
model = load_weights("pfs-mv-default").model.eval()
mc = model.config
z = np.load(f"{set_dir}/testset.npz")
images, angles, item, ids = z["images"], z["angles_deg"], z["item"], z["ids"]
cc = load_cache_config(f"{set_dir}/cache")


def crop_variant(x, zoom, dx, dy):
    """x [B,3,H,W]; sample the square of side H/zoom centred at (dx, dy) px, back to H (bilinear)."""
    b, _, h, _ = x.shape
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0 / zoom
    theta[:, 0, 2] = 2 * dx / h
    theta[:, 1, 2] = 2 * dy / h
    grid = F.affine_grid(theta, x.shape, align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


VARIANTS = {"id": (1.0, 0, 0), "zin": (1.1, 0, 0), "zout": (0.9, 0, 0),
            "sxp": (1.0, 5, 0), "sxm": (1.0, -5, 0), "syp": (1.0, 0, 5), "sym": (1.0, 0, -5)}
feats = {}
outs = {k: [] for k in VARIANTS}
with torch.no_grad():
    for it in sorted(set(item.tolist())):
        with np.load(f"{set_dir}/cache/samples/{ids[it]}.npz") as zz:
            vs = zz["views"]
        fs = []
        for sh, fl in TTA_TRANSFORMS:
            v = select_views(vs, cc.view_az_step_deg, cc.view_elevations_deg, mc.view_azimuths_deg,
                             mc.view_elevations_deg, int(round(sh / cc.view_az_step_deg)), fl)
            x = np.repeat(v[:, None], 3, axis=1).astype(np.float32) / 255.0
            fs.append(model.encode_shape(torch.as_tensor(x)[None])[0])
        idx = np.where(item == it)[0]
        imgs = torch.as_tensor(images[idx].transpose(0, 3, 1, 2).astype(np.float32) / 255.0)
        for k, (zm, dx, dy) in VARIANTS.items():
            xi = imgs if k == "id" else crop_variant(imgs, zm, dx, dy)
            o = model.forward_tta(xi, [f[None].expand(len(idx), -1) for f in fs], TTA_TRANSFORMS)
            outs[k].append({a: o[a] for a in o})
        print(it, flush=True)

cat = {k: {a: torch.cat([o[a] for o in v]) for a in v[0]} for k, v in outs.items()}


def score(o):
    dec = decode_viewpoints(o, mc, top_k=1)
    e = np.array([geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*p)), viewpoint_to_rotation(Viewpoint(*g)))
                  for p, g in zip(dec.angles_deg, angles.astype(float))])
    return e


res = {}
combos = {k: [k] for k in VARIANTS}
combos.update({"id+zin+zout": ["id", "zin", "zout"], "id+shifts": ["id", "sxp", "sxm", "syp", "sym"],
               "all": list(VARIANTS), "id+zin": ["id", "zin"]})
for name, ks in combos.items():
    e = score(average_outputs([cat[k] for k in ks]) if len(ks) > 1 else cat[ks[0]])
    res[name] = {"acc": acc_pi6(e), "med": median_error(e), "err": e.tolist()}
    print(name, round(acc_pi6(e), 1), round(median_error(e), 2), flush=True)
json.dump(res, open(out_path, "w"))
torch.save(cat, out_path.replace(".json", ".pt"))

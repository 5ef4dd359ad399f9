"""Session 11: ranking tuples for a trained comparator head (outside the repo).

For training-split meshes of the cache (never the validation or novel meshes), compose a query as the
training loop does (realism 2, training backgrounds; no flip, no shape shift), render grey crops at its
ground-truth rotation and at perturbations of it (random camera-frame axes, 1.25-30 deg, and the
azimuth flip), and store the match trunk's features (before normalisation) of the query and the renders.

  cmp_gen.py OUT.npz --split train --samples 2000 --shard k --nshards n
"""
import argparse
import json
import math
import time

import numpy as np
import torch

ap = argparse.ArgumentParser()
ap.add_argument("out"); ap.add_argument("--split", default="train"); ap.add_argument("--samples", type=int, default=2000)
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
ap.add_argument("--seed", type=int, default=11)
ap.add_argument("--images", action="store_true", help="also store the match encoder's grey 112 px inputs (uint8)")
a = ap.parse_args()
torch.set_num_threads(1)

from pfs_cli.data.corpora import load_manifests
from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
from pfs_cli.refine import Refiner, RefineConfig, flipped
from pfs_cli.render import Renderer
from pfs_cli.weights import load_weights

MANIFESTS = [f"/work/cache/pfs/sub/{c}.json" for c in ("sh3d", "pybullet", "procedural")]
ANGLES = [1.25, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0]  # two random axes each
entries = {e.id: e for e in load_manifests(MANIFESTS)}
items = cache_items("/work/cache/pfs/cache15", MANIFESTS, splits=(a.split,))
model = load_weights("pfs-mv-default").model.eval()
ref = Refiner(model, Renderer(), RefineConfig())
aug = AugmentConfig(realism=2.0, azimuth_shift_deg=0.0, flip_prob=0.0, lowres_prob=0.3)
import types
ds = SampleDataset(items, types.SimpleNamespace(**{**vars(model.config), "encoder": "none"}), aug, seed=a.seed + 100 * (a.split != "train"))


def axis_angle(axis, deg):
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def grey112(images):
    """The match encoder's input before signed_norm, as uint8 (SpatialMatchEncoder.forward)."""
    import torch.nn.functional as F
    x = images.float()
    g = (x * x.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(-3, keepdim=True)
    g = F.interpolate(g, size=(112, 112), mode="bilinear", align_corners=False, antialias=True)
    return (g[:, 0] * 255).round().clamp(0, 255).numpy().astype(np.uint8)


def trunk(images):
    with torch.inference_mode():
        return model.match_encoder(images.float()).numpy().astype(np.float16)


rng = np.random.default_rng([a.seed, a.shard, a.split == "train"])
qf, rf, ang, ids, qi, ri = [], [], [], [], [], []
t0 = time.time()
mesh_id, mesh = None, None
keys = [k for k in range(a.samples) if k % a.nshards == a.shard]
# keys in mesh order, so each mesh is loaded once per run of its samples
order = sorted(keys, key=lambda k: (ds.draw_params(np.random.default_rng([ds.seed, k]))["item"], k))
for n, k in enumerate(order):
    s = ds[k]
    item = ds.items[int(s["mesh_index"])]
    if item.id != mesh_id:
        ref.renderer.close()
        e = entries[item.id]
        mesh = load_mesh(e.path, up=e.up)
        mesh_id = item.id
    vp = Viewpoint(*map(float, s["angles_deg"]))
    Rgt = viewpoint_to_rotation(vp)
    rots, angs = [Rgt], [0.0]
    for d in ANGLES:
        for _ in range(2):
            rots.append(axis_angle(rng.normal(size=3), d) @ Rgt)
            angs.append(d)
    Rf = viewpoint_to_rotation(flipped(vp))
    rots += [Rf, axis_angle(rng.normal(size=3), 10.0) @ Rf]
    angs += [180.0, 180.0]
    crops = ref.render_crops(mesh, rots, 3.5)
    qf.append(trunk(torch.as_tensor(s["image"])[None])[0])
    rf.append(trunk(crops))
    if a.images:
        qi.append(grey112(torch.as_tensor(s["image"])[None])[0])
        ri.append(grey112(crops))
    ang.append(angs)
    ids.append(item.id)
    if n % 50 == 0:
        print(n, len(order), f"{time.time() - t0:.0f}s", flush=True)
np.savez(a.out, q=np.stack(qf), r=np.stack(rf), ang=np.array(ang, np.float32), ids=np.array(ids), **({"qimg": np.stack(qi), "rimg": np.stack(ri)} if a.images else {}),
         meta=json.dumps({"split": a.split, "samples": a.samples, "shard": a.shard, "nshards": a.nshards,
                          "seed": a.seed, "angles": ANGLES}))
print("done", len(order), f"{time.time() - t0:.0f}s")

import json, sys, time, torch
from pathlib import Path
sys.path.insert(0, "/work/main")
torch.set_num_threads(1)
from pfs_cli.images import load_image
from pfs_cli.mesh import load_mesh
from pfs_cli.predict import Predictor
from pfs_cli.refine import Refiner
from pfs_cli.camera import Intrinsics
import pfs_cli.refine as rf
T = {"render": 0.0, "crop": 0.0, "features": 0.0, "nimg": 0}
orig_rc, orig_f = Refiner.render_crops, Refiner.features
def rc(self, mesh, rotations, distance):
    t = time.perf_counter(); out = orig_rc(self, mesh, rotations, distance); T["render"] += time.perf_counter() - t; return out
def ft(self, images):
    t = time.perf_counter(); out = orig_f(self, images); T["features"] += time.perf_counter() - t; T["nimg"] += len(images); return out
Refiner.render_crops, Refiner.features = rc, ft
orig_rg = rf.Refiner.__init__
mesh = load_mesh("samples/horse.obj")
for bf16 in (False, True):
    p = Predictor(None, bf16=bf16) if bf16 else Predictor(None)
    emb = p.embed_mesh(mesh)
    for k in ("00", "01"):
        gt = json.loads(Path(f"samples/photos/horse_{k}.json").read_text())
        img = load_image(f"samples/photos/horse_{k}.jpg")
        for key in T: T[key] = 0
        t = time.perf_counter()
        est = p.predict([img], [gt["bbox"]], emb, [Intrinsics(**gt["intrinsics"])], top_k=1)
        tot = time.perf_counter() - t
        print(f"bf16={bf16} photo {k}: total {tot:.2f} s, render+crop {T['render']:.2f} (features inside not counted), features {T['features']:.2f} for {T['nimg']} images")

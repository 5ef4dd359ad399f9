"""Session 9 refinement trials (outside the repo). Stage net: network TTA outputs; stage ref: per-start searches."""
import json, sys, time, argparse
from pathlib import Path
import numpy as np
import torch

ap = argparse.ArgumentParser()
ap.add_argument("stage"); ap.add_argument("testset"); ap.add_argument("out")
ap.add_argument("--shard", type=int, default=0); ap.add_argument("--nshards", type=int, default=1)
ap.add_argument("--limit", type=int, default=0)
ap.add_argument("--steps", default="10,5,2.5,1.25"); ap.add_argument("--moves", type=int, default=5)
ap.add_argument("--mirror", action="store_true"); ap.add_argument("--alts", type=int, default=0)
# session 10: only the starts (az, -el, ip) and (az + 180, -el, ip) instead of network / flip / alternatives
ap.add_argument("--el-mirror", action="store_true")
# session 11: score with a trained comparator head (cmp_train.py) on the match trunk's features
ap.add_argument("--head", default="")
# session 14: another network (its manifest must name a comparator only for cmp_choose.py) and its net.npz
ap.add_argument("--weights", default="pfs-mv-default"); ap.add_argument("--net", default="")
ap.add_argument("--distance", type=float, default=3.5); ap.add_argument("--render-px", type=int, default=128)
a = ap.parse_args()
torch.set_num_threads(1)
import pfs_cli.model as pm
from pfs_cli.synthetic_eval import evaluate_synthetic
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation, rotation_to_viewpoint, geodesic_error_deg

tdir = Path(a.testset)
if a.stage == "net":
    cap, probs = [], []
    orig = pm.decode_viewpoints
    def dec(out, mc, top_k=1):
        d = orig(out, mc, top_k=8); cap.append(d)
        probs.append({k: torch.softmax(out[f"{k}_logits"].float(), 1).numpy() for k in ("azimuth", "elevation", "inplane")}); return d
    pm.decode_viewpoints = dec
    rep = evaluate_synthetic(a.weights, tdir, tta=True, refine=False)
    np.savez(a.out, angles=np.concatenate([d.angles_deg for d in cap]), topk=np.concatenate([d.topk_angles_deg for d in cap]),
             topk_scores=np.concatenate([d.topk_scores for d in cap]), conf=np.concatenate([d.confidence for d in cap]),
             **{f"p_{k}": np.concatenate([p[k] for p in probs]) for k in ("azimuth", "elevation", "inplane")})
    print("net", rep["overall"]); sys.exit()

from pfs_cli.weights import load_weights
from pfs_cli.refine import Refiner, RefineConfig, move, flipped, _GRID_MOVES, _AXIS_MOVES
from pfs_cli.render import Renderer
from pfs_cli.mesh import load_mesh
ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(a.net or str(tdir / "net.npz")))
entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
model = load_weights(a.weights).model.eval()
R = Refiner(model, Renderer(), RefineConfig(render_px=a.render_px))
if a.head:
    import importlib.util
    spec = importlib.util.spec_from_file_location("cmp_head", str(Path(__file__).with_name("cmp_head.py")))
    cmp_head = importlib.util.module_from_spec(spec); spec.loader.exec_module(cmp_head)
    comparator = cmp_head.load_comparator(a.head, model)
    def _features(images):
        with torch.inference_mode():
            return comparator(images)
    R.features = _features
steps = [float(s) for s in a.steps.split(",")]
n = len(ts["images"]) if not a.limit else a.limit
out = open(a.out, "a")
done = set()
mesh_id, mesh = None, None
for i in range(n):
    if i % a.nshards != a.shard: continue
    t0 = time.perf_counter()
    mid = str(ts["ids"][int(ts["item"][i])])
    if mid != mesh_id:
        R.renderer.close(); mesh = load_mesh(entries[mid]["path"], up=entries[mid]["up"]); mesh_id = mid
    img = torch.as_tensor(ts["images"][i].transpose(2, 0, 1).astype(np.float32) / 255.0)
    qs = [img] + ([img.flip(-1)] if a.mirror else [])
    q = R.features(torch.stack(qs))
    def score(rots):
        crops = R.render_crops(mesh, rots, a.distance)
        f = R.features(crops) @ q[0]
        if a.mirror:
            f = 0.5 * (f + R.features(crops.flip(-1)) @ q[1])
        return f.numpy()
    vp0 = Viewpoint(*map(float, net["angles"][i]))
    starts = [vp0, flipped(vp0)]
    if a.el_mirror:
        starts = [Viewpoint(vp0.azimuth_deg, -vp0.elevation_deg, vp0.inplane_deg),
                  Viewpoint(vp0.azimuth_deg + 180.0, -vp0.elevation_deg, vp0.inplane_deg)]
    for alt in ([] if a.el_mirror else net["topk"][i][1:]):
        if len(starts) >= 2 + a.alts: break
        Ra = viewpoint_to_rotation(Viewpoint(*map(float, alt)))
        if all(geodesic_error_deg(Ra, viewpoint_to_rotation(s)) > 25 for s in starts):
            starts.append(Viewpoint(*map(float, alt)))
    gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
    recs = []
    renders = 0
    for s in starts:
        cur = viewpoint_to_rotation(s); cs = float(score([cur])[0]); s0 = cs; renders += 1
        for k, st in enumerate(steps):
            mv = _GRID_MOVES if k == 0 else _AXIS_MOVES
            for _ in range(a.moves):
                c = [move(cur, m, st) for m in mv]; sc = score(c); renders += len(c)
                j = int(np.argmax(sc))
                if sc[j] <= cs: break
                cur, cs = c[j], float(sc[j])
        v = rotation_to_viewpoint(cur)
        recs.append({"start": [s.azimuth_deg, s.elevation_deg, s.inplane_deg], "start_score": s0, "score": cs,
                     "vp": [v.azimuth_deg, v.elevation_deg, v.inplane_deg], "err": geodesic_error_deg(cur, gt),
                     "start_err": geodesic_error_deg(viewpoint_to_rotation(s), gt)})
    out.write(json.dumps({"i": i, "cat": str(ts["categories"][int(ts["item"][i])]), "conf": net["conf"][i].tolist(),
                          "starts": recs, "renders": renders, "sec": time.perf_counter() - t0}) + "\n"); out.flush()

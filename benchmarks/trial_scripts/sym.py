"""Session 15: the front-back confusions the choice among the starts gets wrong, and how alike their renders are.

For each validation sample of session 9's records whose default-rule choice (3 starts, match score + 0.015 log p,
before the polish) misses while another start hits, the grey renders of the truth, the chosen result and the
best start's result (as the search renders them) and the mean absolute difference of their grey levels.

  sym.py > OUT.txt
"""
import json, glob, numpy as np, torch
from pathlib import Path
torch.set_num_threads(1)
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, angle_to_bin, viewpoint_to_rotation, geodesic_error_deg
from pfs_cli.refine import RefineConfig, Refiner
from pfs_cli.render import Renderer
from pfs_cli.weights import load_weights
lw = load_weights("pfs-mv-default"); R = Refiner(lw.model.eval(), Renderer(), RefineConfig(), comparator=lw.comparator.eval())
for tset, pat in (("valset-w", "val_a2_s*"), ("valset-w2", "val2_a2_s*")):
    tdir = Path("/work/cache/pfs") / tset
    ts = dict(np.load(tdir / "testset.npz")); net = dict(np.load(tdir / "net.npz"))
    entries = {e["id"]: e for e in json.loads((tdir / "testset_manifest.json").read_text())["entries"]}
    def logp(i, vp):
        return float(sum(np.log(net[f"p_{k}"][i][int(angle_to_bin(k, v)[0])] + 1e-6) for k, v in zip(("azimuth", "elevation", "inplane"), vp)))
    recs = sorted((json.loads(l) for f in glob.glob(f"/work/cache/pfs/s9/{pat}.jsonl") for l in open(f)), key=lambda r: r["i"])
    for r in recs:
        st = r["starts"][:3]; i = r["i"]
        ch = max(st, key=lambda s: s["score"] + 0.015 * logp(i, s["vp"]))
        best = min(st, key=lambda s: s["err"])
        if not (ch["err"] >= 30 and best["err"] < 30): continue
        mid = str(ts["ids"][int(ts["item"][i])]); e = entries[mid]
        mesh = load_mesh(e["path"], up=e["up"]); R.renderer.close()
        gt = viewpoint_to_rotation(Viewpoint(*map(float, ts["angles_deg"][i])))
        rc, rb = viewpoint_to_rotation(Viewpoint(*ch["vp"])), viewpoint_to_rotation(Viewpoint(*best["vp"]))
        crops = R.render_crops(mesh, [gt, rc, rb], 3.5)
        g = crops.mean(1)
        diff_cb = float((g[1] - g[2]).abs().mean()); diff_gb = float((g[0] - g[2]).abs().mean()); diff_gc = float((g[0] - g[1]).abs().mean())
        print(f"{tset} i={i:3d} {e.get('category', mid)[:18]:18s} chosen err {ch['err']:6.1f} best {best['err']:5.1f} sep {geodesic_error_deg(rc, rb):6.1f} "
              f"|gt-chosen| {diff_gc:.3f} |gt-best| {diff_gb:.3f} id {mid[:40]}", flush=True)

"""Session 11: fine-tune a copy of the match trunk's last blocks as the refinement's comparator (outside the repo).

On the tuples of ``cmp_gen.py --images`` (grey 112 px inputs): the frozen blocks before ``--first-block`` are run
once; the copied blocks from there on are trained (batch norm in eval mode, as in the pose stage) with the
soft cross-entropy of cmp_train.py over each tuple's 19 renders, plus an L2 pull towards their start.

  cmp_ft.py OUT.pt --train tri_0.npz tri_1.npz --val vai_0.npz vai_1.npz [--first-block 11] [--epochs 6]
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from cmp_head import FineTunedTrunk  # noqa: E402
from cmp_train_metrics import metrics  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("out"); ap.add_argument("--train", nargs="+"); ap.add_argument("--val", nargs="+")
ap.add_argument("--first-block", type=int, default=11); ap.add_argument("--epochs", type=int, default=6)
ap.add_argument("--lr", type=float, default=1e-4); ap.add_argument("--tau", type=float, default=2.5)
ap.add_argument("--l2", type=float, default=0.0); ap.add_argument("--batch", type=int, default=32)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--cands", type=int, default=19, help="renders per tuple and step: the truth and a random rest")
a = ap.parse_args()
torch.manual_seed(a.seed)
torch.set_num_threads(2)

from pfs_cli.weights import load_weights  # noqa: E402

model = load_weights("pfs-mv-default").model.eval()
ft = FineTunedTrunk(model.match_encoder, a.first_block)
ft.eval()
for p in model.parameters():
    p.requires_grad_(False)


def maps_of(files):
    """Frozen maps [N, 20, C, h, w] (fp16) of the query (index 0) and the 19 renders, and the angles [N, 19]."""
    M, A = [], []
    for f in files:
        d = np.load(f)
        imgs = np.concatenate([d["qimg"][:, None], d["rimg"]], 1)  # [n, 20, 112, 112]
        n = len(imgs)
        flat = torch.from_numpy(imgs.reshape(-1, 1, 112, 112))
        out = []
        with torch.inference_mode():  # channels-last batches of 64: 3.2 ms an image (512 fp32: 11.6)
            for i in range(0, len(flat), 64):
                x = (flat[i:i + 64].float() / 255.0).contiguous(memory_format=torch.channels_last)
                out.append(ft.bottom(x).half().contiguous())
        m = torch.cat(out)
        M.append(m.view(n, 20, *m.shape[1:]))
        A.append(torch.from_numpy(d["ang"]))
    return torch.cat(M), torch.cat(A)


t0 = time.time()
ft.enc.net.to(memory_format=torch.channels_last)
cache = Path(a.out).with_name(f"maps_b{a.first_block}_" + "_".join(Path(f).stem for f in a.train + a.val) + ".pt")
if cache.exists():
    Mt, At, Mv, Av = torch.load(cache)
else:
    Mt, At = maps_of(a.train)
    Mv, Av = maps_of(a.val)
    torch.save((Mt, At, Mv, Av), cache)
print("maps", tuple(Mt.shape), tuple(Mv.shape), f"{time.time() - t0:.0f}s", flush=True)


def scores(M):
    n, k = M.shape[:2]
    f = ft.head(M.flatten(0, 1).float()).view(n, k, -1)
    return torch.einsum("nd,nkd->nk", f[:, 0], f[:, 1:])


def eval_scores(M):
    with torch.inference_mode():
        return torch.cat([scores(M[i:i + 100]) for i in range(0, len(M), 100)])


base = metrics(eval_scores(Mv), Av)
print("start (the shipped trunk):", json.dumps({k: round(v, 3) for k, v in base.items()}), flush=True)
params = [p for p in ft.top.parameters()]
for p in params:
    p.requires_grad_(True)
p0 = [p.detach().clone() for p in params]
log_scale = torch.nn.Parameter(torch.tensor(3.0))
opt = torch.optim.Adam(params + [log_scale], lr=a.lr)
target = F.softmax(-At / a.tau, dim=1)
n = len(Mt)
best, hist = None, []
for ep in range(a.epochs):
    perm = torch.randperm(n)
    tot, t1 = 0.0, time.time()
    for i in range(0, n - a.batch + 1, a.batch):
        idx = perm[i:i + a.batch]
        M, T = Mt[idx], target[idx]
        if a.cands < 19:  # the query, the truth and a random subset of the other renders
            keep = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(18)[:a.cands - 1]]).sort().values
            M, T = M[:, torch.cat([torch.zeros(1, dtype=torch.long), keep + 1])], T[:, keep]
            T = T / T.sum(1, keepdim=True)
        s = scores(M) * log_scale.exp()
        loss = -(T * F.log_softmax(s, 1)).sum(1).mean()
        if a.l2 > 0:
            loss = loss + a.l2 * sum(((p - q) ** 2).sum() for p, q in zip(params, p0))
        opt.zero_grad(); loss.backward(); opt.step()
        tot += float(loss.detach()) * len(idx)
    m = metrics(eval_scores(Mv), Av)
    mt = metrics(eval_scores(Mt[:1000]), At[:1000])
    hist.append({"epoch": ep, "loss": tot / n, "val": m, "train": mt})
    print(ep, f"loss {tot / n:.3f} {time.time() - t1:.0f}s train top1 {mt['top1_gt']:.3f} gt>10 {mt['gt>10']:.3f}",
          json.dumps({k: round(v, 3) for k, v in m.items()}), flush=True)
    if best is None or m["mean_top_angle"] < best[0]:
        best = (m["mean_top_angle"], ep, {k: v.detach().clone() for k, v in ft.top.state_dict().items()})
    torch.save({"kind": "ft", "first_block": a.first_block, "state": best[2], "best_epoch": best[1],
                "args": vars(a), "start_val": base, "history": hist}, a.out)
print("best epoch", best[1], "val mean top angle", round(best[0], 3))

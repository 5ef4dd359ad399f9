"""Session 11: train a comparator head on the tuples of cmp_gen.py (outside the repo).

The head maps the match trunk's features [C * 16] (C channels x 4 x 4 cells) to g = W (f_cell - b) per cell
(W: C' x C, initialised to the identity, b: C, initialised to 0), optionally times a weight per cell; the
score is the cosine of g(query) and g(render). Loss: soft cross-entropy over each tuple's 19 renders, the
target p_k ~ exp(-angle_k / tau). Reported on the validation tuples next to the plain cosine (identity head).

  cmp_train.py OUT.pt --train tr_0.npz tr_1.npz --val va_0.npz va_1.npz [--dim 192] [--epochs 30]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from cmp_head import Head  # noqa: E402
from cmp_train_metrics import metrics  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("out"); ap.add_argument("--train", nargs="+"); ap.add_argument("--val", nargs="+")
ap.add_argument("--dim", type=int, default=192); ap.add_argument("--epochs", type=int, default=30)
ap.add_argument("--lr", type=float, default=1e-3); ap.add_argument("--tau", type=float, default=2.5)
ap.add_argument("--wd", type=float, default=1e-3, help="pull of W towards the identity (and b to 0)")
ap.add_argument("--cells", action="store_true", help="also learn a weight per cell")
ap.add_argument("--batch", type=int, default=128); ap.add_argument("--seed", type=int, default=0)
a = ap.parse_args()
torch.manual_seed(a.seed)
torch.set_num_threads(2)


def load(files):
    ds = [np.load(f) for f in files]
    return (torch.from_numpy(np.concatenate([d["q"] for d in ds]).astype(np.float32)),
            torch.from_numpy(np.concatenate([d["r"] for d in ds]).astype(np.float32)),
            torch.from_numpy(np.concatenate([d["ang"] for d in ds])))


def scores(head, q, r):
    return torch.einsum("nd,nkd->nk", head(q), head(r))


qt, rt, at = load(a.train)
qv, rv, av = load(a.val)
C = qt.shape[1] // 16
print("train", tuple(rt.shape), "val", tuple(rv.shape))
ident = Head(C, C, False)
with torch.no_grad():
    base = metrics(scores(ident, qv, rv), av)
print("identity (the plain cosine):", json.dumps({k: round(v, 3) for k, v in base.items()}))
head = Head(C, a.dim, a.cells)
if a.dim != C:
    with torch.no_grad():
        head.W.copy_(torch.linalg.qr(torch.randn(C, a.dim))[0].T)
W0 = head.W.detach().clone()
opt = torch.optim.Adam(head.parameters(), lr=a.lr)
target = F.softmax(-at / a.tau, dim=1)
n = len(qt)
best, hist = None, []
for ep in range(a.epochs):
    perm = torch.randperm(n)
    tot = 0.0
    for i in range(0, n, a.batch):
        idx = perm[i:i + a.batch]
        s = scores(head, qt[idx], rt[idx]) * head.log_scale.exp()
        loss = -(target[idx] * F.log_softmax(s, 1)).sum(1).mean()
        loss = loss + a.wd * ((head.W - W0) ** 2).sum() + a.wd * (head.b ** 2).sum()
        opt.zero_grad(); loss.backward(); opt.step()
        tot += float(loss.detach()) * len(idx)
    with torch.no_grad():
        m = metrics(scores(head, qv, rv), av)
        mt = metrics(scores(head, qt[:2000], rt[:2000]), at[:2000])
    hist.append({"epoch": ep, "loss": tot / n, "val": m, "train_top1": mt["top1_gt"]})
    print(ep, f"loss {tot / n:.3f} train top1 {mt['top1_gt']:.3f}", json.dumps({k: round(v, 3) for k, v in m.items()}),
          flush=True)
    if best is None or m["mean_top_angle"] < best[0]:
        best = (m["mean_top_angle"], ep, {k: v.detach().clone() for k, v in head.state_dict().items()})
print("best epoch", best[1], "val mean top angle", round(best[0], 3))
torch.save({"state": best[2], "C": C, "dim": a.dim, "cells": a.cells, "args": vars(a), "identity_val": base,
            "history": hist}, a.out)

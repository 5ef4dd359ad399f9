"""Session 12: a comparator fine-tuned with extra weight on the front-back choice (outside the repo).

As `pfs train-comparator` (pfs_cli.comparator_training.fine_tune: the same tuples, copies, soft cross-entropy),
plus ``--flip-weight`` times a pairwise loss softplus(scale * (s_flip - s_truth)) for the tuple's two flip renders
(the azimuth flip and the flip turned by 10 deg). Writes a weight set (a copy of the network + the comparator)
into OUT_DIR for cmp_choose.py --weights.

  cmp_flip.py RUN_DIR OUT_DIR [--flip-weight 1.0] [--epochs 3] [--train-chunks N] [--threads 2]
"""
import argparse
import json
import shutil
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from pfs_cli import comparator_training as ct
from pfs_cli.model.encoders import MatchComparator
from pfs_cli.weights import load_weights, resolve_weights, save_comparator

ap = argparse.ArgumentParser()
ap.add_argument("run_dir"); ap.add_argument("out_dir")
ap.add_argument("--flip-weight", type=float, default=1.0); ap.add_argument("--epochs", type=int, default=3)
ap.add_argument("--train-chunks", type=int, default=0, help="use only the first N training chunks (0 = all)")
ap.add_argument("--threads", type=int, default=2)
a = ap.parse_args()
cfg = ct.ComparatorConfig(**{k: tuple(v) if isinstance(v, list) else v
                             for k, v in json.loads(Path(a.run_dir, "config.json").read_text()).items()})
torch.set_num_threads(a.threads)
torch.manual_seed(cfg.seed)
files = ct.chunk_plan(cfg)
model = load_weights(cfg.weights).model.eval()
for p in model.parameters():
    p.requires_grad_(False)
enc = model.match_encoder
enc.net.to(memory_format=torch.channels_last)
comp = MatchComparator.from_match_encoder(enc, cfg.first_block).eval()
t0 = time.time()
train_files = [p for s, _, p in files if s == "train"]
Mt, At = ct._frozen_maps(comp, enc, train_files[:a.train_chunks or None])
Mv, Av = ct._frozen_maps(comp, enc, [p for s, _, p in files if s == "val"])
print("maps", f"{time.time() - t0:.0f}s", flush=True)
print("start", ct.ranking_metrics(ct._eval_scores(comp, enc, Mv), Av), flush=True)
params = list(comp.top.parameters())
for p in params:
    p.requires_grad_(True)
log_scale = torch.nn.Parameter(torch.tensor(3.0))
opt = torch.optim.Adam(params + [log_scale], lr=cfg.lr)
target = F.softmax(-At / cfg.tau_deg, dim=1)
n, k, R = len(Mt), cfg.renders_per_step, ct.RENDERS_PER_TUPLE
best = None
for ep in range(a.epochs):
    perm = torch.randperm(n)
    t1 = time.time()
    for i in range(0, n - cfg.batch_size + 1, cfg.batch_size):
        idx = perm[i:i + cfg.batch_size]
        # the truth, the two flips and a random rest, k renders in all
        rest = 1 + torch.randperm(R - 3)[:k - 3]
        keep = torch.cat([torch.zeros(1, dtype=torch.long), rest, torch.tensor([R - 2, R - 1])]).sort().values
        M = Mt[idx][:, torch.cat([torch.zeros(1, dtype=torch.long), keep + 1])]
        T = target[idx][:, keep]
        T = T / T.sum(1, keepdim=True)
        s = ct._scores(comp, enc, M) * log_scale.exp()
        loss = -(T * F.log_softmax(s, 1)).sum(1).mean()
        flips = (keep >= R - 2).nonzero()[:, 0]
        loss = loss + a.flip_weight * F.softplus(s[:, flips] - s[:, :1]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    m = ct.ranking_metrics(ct._eval_scores(comp, enc, Mv), Av)
    print(ep, f"{time.time() - t1:.0f}s", json.dumps(m), flush=True)
    if best is None or m["mean_top_angle"] < best[0]:
        best = (m["mean_top_angle"], ep, {kk: v.detach().clone() for kk, v in comp.top.state_dict().items()}, m)
comp.top.load_state_dict(best[2])
src = resolve_weights(cfg.weights)
out = Path(a.out_dir) / src.name
out.parent.mkdir(parents=True, exist_ok=True)
shutil.copyfile(src, out)
man = json.loads(src.with_suffix(".json").read_text())
man.pop("refine_comparator", None)
out.with_suffix(".json").write_text(json.dumps(man, indent=2))
print(save_comparator(comp.eval(), out, {"kind": "trial", "trainer": "cmp_flip.py", "flip_weight": a.flip_weight,
                                          "best_epoch": best[1]}, {"validation_tuples": {"trained": best[3]}}))

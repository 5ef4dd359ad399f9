"""Session 11: write a cmp_ft.py comparator beside a weight file as its refinement comparator (pfs_cli.weights.save_comparator).

  cmp_ship.py FT.pt WEIGHTS.pt
"""
import sys

import torch

from pfs_cli.model.encoders import MatchComparator
from pfs_cli.weights import save_comparator

ft_path, weights = sys.argv[1], sys.argv[2]
d = torch.load(ft_path, weights_only=False)
assert d["kind"] == "ft"
comp = MatchComparator(d["first_block"])
comp.top.load_state_dict(d["state"])
best = d["history"][d["best_epoch"]]
args = d["args"]
prov = {
    "kind": "trained",
    "trainer": "benchmarks/trial_scripts/cmp_ft.py (session 11)",
    "data": {"tuples": "benchmarks/trial_scripts/cmp_gen.py --images --seed 21: 8000 training-split tuples "
                       "(cache /work/cache/pfs/cache15, manifests /work/cache/pfs/sub/*.json, split train), "
                       "600 validation-split tuples for the epoch choice",
             "per_tuple": "a training-style query (realism 2) and 19 grey renders: the truth, 2 random-axis "
                          "turns each of 1.25-30 deg, the azimuth flip and the flip turned by 10 deg"},
    "command": "cmp_ft.py OUT --train tri_0.npz tri_1.npz --val vai_0.npz vai_1.npz "
               f"--first-block {args['first_block']} --cands {args['cands']} --epochs {args['epochs']}",
    "args": args,
    "best_epoch": d["best_epoch"],
    "start_weights": "pfs-mv-default (sha256 c4e27875...): the copied blocks' starting values",
}
metrics = {"validation_tuples": {"start": d["start_val"], "trained": best["val"]}}
print(save_comparator(comp, weights, prov, metrics))

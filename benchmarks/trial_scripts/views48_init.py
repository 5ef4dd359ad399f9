"""Session 17: the 48-view model at its initialisation (the shipped network grown by pfs_cli.train.init_model_from:
the new views' fusion columns zero, their skip columns the scaled Gaussian prior), no training, the network alone:
    views48_init.py /work/cache/pfs/valset-w
"""
import json
import sys

from pfs_cli.model.posenet import PoseNet
from pfs_cli.synthetic_eval import evaluate_synthetic
from pfs_cli.train import TrainConfig, init_model_from

cfg = TrainConfig.load("benchmarks/train_configs/mv_48views.json")
model = PoseNet(cfg.model_config(64))
print(init_model_from(model, cfg.init_from))
model.eval()
tr = [(s, f) for f in (False, True) for s in (0, 15, 30, 45)]
for sd in sys.argv[1:]:
    r = evaluate_synthetic(model, sd, tta=tr)
    hits = sum(1 for s in r["samples"] if s["err_deg"] < 30.0)
    print(json.dumps({"set": sd.rstrip("/").split("/")[-1], "variant": "init48 default8", "acc": round(r["overall"]["acc_pi6"], 2),
                      "med": round(r["overall"]["median_err_deg"], 2), "hits": hits, "s": round(r["seconds"], 1)}), flush=True)

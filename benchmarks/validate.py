"""Validation accuracy of weights on a training config's held-out validation meshes (no TTA).

    .venv/bin/python benchmarks/validate.py CONFIG.json WEIGHTS [WEIGHTS ...] [--samples 512]

The same fixed samples for every weights file (composed at the config's val_realism from its cache's
val meshes; seeded, independent of the model), so runs can be compared before any test-set number:
the shipping decisions of benchmarks/trials.md are made on these. Prints one JSON line per weights.
"""

import argparse
import json

import torch

from pfs_cli.train import TrainConfig, evaluate_batches, make_datasets
from pfs_cli.train.stream import collate_samples
from pfs_cli.weights import load_weights

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("weights", nargs="+")
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    cfg = TrainConfig.load(a.config, overrides={"val_samples": a.samples})
    for w in a.weights:
        lw = load_weights(w)
        _, val_ds, _ = make_datasets(cfg, lw.config)
        batches = [collate_samples([val_ds[k] for k in range(i, min(i + 32, len(val_ds)))]) for i in range(0, len(val_ds), 32)]
        r = evaluate_batches(lw.model, batches, "cpu", True)
        print(json.dumps({"weights": w, "sha256": lw.manifest["sha256"][:12], "config": a.config,
                          **{k: v for k, v in r.items() if k != "errors"}}), flush=True)

"""Session 16: what the pose network reads (no refinement, 8-pass TTA, both validation sets).

Each run replaces one input of the fusion by its mean over the batch of 32 samples (so its scale stays and its
per-sample information goes): the ResNet image feature, or the match logits (the query-view cosines, which also
feed the match skip). (Another mesh's shape is `pfs eval synthetic --random-shape`.)

  ablate.py /work/cache/pfs/valset-w /work/cache/pfs/valset-w2
"""
import json
import sys

import torch

import pfs_cli.model.posenet as pn
from pfs_cli.synthetic_eval import evaluate_synthetic
from pfs_cli.weights import load_weights

model = load_weights("pfs-mv-default").model
orig_fe, orig_ml = pn.PoseNet.forward_encoded, pn.PoseNet._match_logits
mode = {"v": None}


def forward_encoded(self, query, shape_feature):
    if mode["v"] == "image":
        im = query["image"]
        query = dict(query, image=im.mean(0, keepdim=True).expand_as(im))
    return orig_fe(self, query, shape_feature)


def match_logits(self, q, s):
    m = orig_ml(self, q, s)
    return m.mean(0, keepdim=True).expand_as(m) if mode["v"] == "match" else m


pn.PoseNet.forward_encoded, pn.PoseNet._match_logits = forward_encoded, match_logits
for sd in sys.argv[1:]:
    for v in (None, "image", "match"):
        mode["v"] = v
        with torch.inference_mode():
            r = evaluate_synthetic(model, sd, tta=True)
        print(json.dumps({"set": sd.split("/")[-1], "ablated": v, "acc": round(r["overall"]["acc_pi6"], 2),
                          "med": round(r["overall"]["median_err_deg"], 2)}), flush=True)

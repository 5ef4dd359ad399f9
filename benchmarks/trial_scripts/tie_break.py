"""Session 16: a tie-break in the choice among the starts' polished results (cmp_choose.py records, 3 starts).

The default rule picks the start with the best match score + 0.015 x log p. The tie-break takes every start
within DELTA of that best value and picks among them by another quantity: the network's log probability before
(lp0) or after the polish (lp), or the comparator's score before (c0) or after the polish (c).

  tie_break.py s16   the shipped comparator's records (cmp_choose.py --starts 3, this session)
  tie_break.py s12   session 12's records, scored by session 11's comparator (ft12)
"""
import glob
import json
import sys

import numpy as np

RECORDS = {"s16": {"w": "/work/cache/pfs/s16/ch3_w.jsonl", "w2": "/work/cache/pfs/s16/ch3_w2.jsonl"},
           "s12": {"w": "/work/cache/pfs/s12/ch_w_s*.jsonl", "w2": "/work/cache/pfs/s12/ch_w2_s*.jsonl"}}


def load(p):
    return sorted((json.loads(line) for f in glob.glob(p) for line in open(f)), key=lambda r: r["i"])


data = {k: load(p) for k, p in RECORDS[sys.argv[1] if len(sys.argv) > 1 else "s16"].items()}


def rule(r, d, tb, w=0.015):
    st = r["starts"][:3]
    k = [s["score"] + w * s["lp0"] for s in st]
    b = int(np.argmax(k))
    cand = [i for i in range(len(st)) if k[b] - k[i] <= d]
    return st[max(cand, key=lambda i: st[i][tb])]["err"]


for tb in ("lp0", "lp", "c", "c0"):
    for d in (0, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05):
        e = {k: np.array([rule(r, d, tb) for r in v]) for k, v in data.items()}
        print(tb, d, {k: int((x < 30).sum()) for k, x in e.items()}, int(sum((x < 30).sum() for x in e.values())))
print("changes vs the default rule (gain, loss):")
for d in (0.01, 0.015, 0.02):
    for k, v in data.items():
        a = np.array([rule(r, 0, "c0") for r in v])
        b = np.array([rule(r, d, "c0") for r in v])
        print(d, k, "changed", int((a != b).sum()), "gain", int(((b < 30) & (a >= 30)).sum()),
              "loss", int(((a < 30) & (b >= 30)).sum()))

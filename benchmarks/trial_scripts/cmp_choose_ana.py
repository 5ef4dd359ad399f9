"""Session 12: rules that choose among the starts' polished results (cmp_choose.py records), both validation sets.

A rule is (number of starts, the score it ranks by, prior weight w): the winner maximises score + w * log p.
  match:  the search's match-feature score of the unpolished result and its log p (the shipped rule), then
          that start's polish
  c0:     the comparator's score of the unpolished result
  c:      the comparator's score after each start's polish (and the polished result's log p)
  m+c:    match score + comparator score after the polish
"""
import glob
import json

import numpy as np

SETS = {"w": "/work/cache/pfs/s12/ch_w_s*.jsonl", "w2": "/work/cache/pfs/s12/ch_w2_s*.jsonl"}


def load(pat):
    return sorted((json.loads(line) for f in glob.glob(pat) for line in open(f)), key=lambda r: r["i"])


def keyf(kind, w):
    if kind == "match":
        return lambda s: s["score"] + w * s["lp0"]
    if kind == "c0":
        return lambda s: s["c0"] + w * s["lp0"]
    if kind == "c":
        return lambda s: s["c"] + w * s["lp"]
    if kind == "m+c":
        return lambda s: s["score"] + s["c"] + w * s["lp"]
    raise ValueError(kind)


def errs(recs, n, kind, w):
    f = keyf(kind, w)
    return np.array([max(r["starts"][:n], key=f)["err"] for r in recs])


def show(e):
    return f"{100 * np.mean(e < 30):5.1f}% / {np.median(e):5.2f}"


data = {k: load(p) for k, p in SETS.items()}
print({k: len(v) for k, v in data.items()})
oracle = {k: np.array([min(s["err"] for s in r["starts"][:3]) for r in v]) for k, v in data.items()}
print("oracle (3 starts, polished):", {k: show(e) for k, e in oracle.items()})
for n in (3, 4):
    for kind in ("match", "c0", "c", "m+c"):
        for w in (0.0, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05):
            e = {k: errs(v, n, kind, w) for k, v in data.items()}
            both = np.concatenate(list(e.values()))
            print(f"n={n} {kind:5s} w={w:<5} " + "  ".join(f"{k} {show(x)}" for k, x in e.items())
                  + f"  both {show(both)}  hits {int((both < 30).sum())}")

"""Session 17: the choice among the starts by match scores at several render distances (choice_dist.py records)
+ w x the network's log probability; the chosen start's result polished by the shipped comparator
(session 16's cmp_choose.py --starts 3 records).
    choice_dist_ana.py
"""
import json

import numpy as np

SETS = {"w": ("/work/cache/pfs/s17/cd_w.json", "/work/cache/pfs/s16/ch3_w.jsonl"),
        "w2": ("/work/cache/pfs/s17/cd_w2.json", "/work/cache/pfs/s16/ch3_w2.jsonl")}
data = {}
for k, (cd, ch) in SETS.items():
    a = {r["i"]: r for r in json.load(open(cd))}
    b = {r["i"]: r for r in (json.loads(line) for line in open(ch))}
    data[k] = [(a[i], b[i]) for i in sorted(b)]
    dev = max(abs(x - y) for r, _ in data[k] for x, y in zip(r["score"], r["d3.5"]))
    print(k, len(data[k]), "max |recorded score - re-rendered 3.5-radii score|:", round(dev, 5))

RULES = {
    "3.5 (default)": lambda r: np.array(r["d3.5"]),
    "recorded score": lambda r: np.array(r["score"]),
    "2.5": lambda r: np.array(r["d2.5"]),
    "5": lambda r: np.array(r["d5"]),
    "mean 2.5/3.5/5": lambda r: (np.array(r["d2.5"]) + np.array(r["d3.5"]) + np.array(r["d5"])) / 3,
    "max 2.5/3.5/5": lambda r: np.maximum.reduce([np.array(r["d2.5"]), np.array(r["d3.5"]), np.array(r["d5"])]),
    "mean 2.5/5": lambda r: (np.array(r["d2.5"]) + np.array(r["d5"])) / 2,
}
for name, f in RULES.items():
    for w in (0.0, 0.01, 0.015, 0.02, 0.03):
        hits = {}
        for k, rows in data.items():
            n = 0
            for r, c in rows:
                st = c["starts"][:3]
                v = f(r)[: len(st)] + w * np.array([s["lp0"] for s in st])
                n += st[int(np.argmax(v))]["err"] < 30
            hits[k] = n
        print(f"{name:18s} w={w:<6} {hits} {sum(hits.values())}")

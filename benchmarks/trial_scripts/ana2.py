exec(open("ana.py").read().split("print(\"oracle3\"")[0])
for k in keys:
    if k == "score": continue
    line = []
    for w in (0.5, 1.0):
        for lam in (0.015, 0.02, 0.03):
            res = evaluate(lambda r: np.array(r["score"]) + w * np.array(r[k]) + lam * (1 + w) * np.array(r["lp"]))
            line.append(f"{w},{lam}:{res[0][0]:.1f}/{res[1][0]:.1f}")
    print(f"{k:14s}", " ".join(line))

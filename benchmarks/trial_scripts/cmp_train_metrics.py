"""Session 11: the ranking metrics of the comparator trials (cmp_train.py, cmp_ft.py)."""


def metrics(s, ang):
    j = s.argmax(1)
    top_ang = ang.gather(1, j[:, None])[:, 0]
    out = {"top1_gt": float((top_ang == 0).float().mean()), "top_within_5": float((top_ang <= 5).float().mean()),
           "mean_top_angle": float(top_ang.clamp(max=40).mean())}
    # ordering: the truth against each perturbation size
    for d in (1.25, 2.5, 5.0, 10.0, 20.0, 180.0):
        m = ang == d
        out[f"gt>{d:g}"] = float((s[:, :1] > s)[m].float().mean())
    return out

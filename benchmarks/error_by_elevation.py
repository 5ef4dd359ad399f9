"""Acc_pi/6 by true camera elevation, from the per-sample records of `pfs eval synthetic` and
`pfs eval bop` reports (report.json), as a markdown table:

    .venv/bin/python benchmarks/error_by_elevation.py NAME=REPORT.json [NAME=REPORT.json ...]
"""

import json
import sys

import numpy as np

BANDS = [(-90, 0), (0, 15), (15, 30), (30, 45), (45, 60), (60, 90)]


def errors_and_elevations(path: str):
    with open(path) as f:
        d = json.load(f)
    if "samples" in d:  # pfs eval synthetic
        return (np.array([s["err_deg"] for s in d["samples"]]), np.array([s["true_deg"][1] for s in d["samples"]]))
    inst = d["instances"]  # pfs eval bop
    return (np.array([r["errors"]["rot_deg"] for r in inst]),
            np.array([r["gt"]["viewpoint"]["elevation"] for r in inst]))


def main(args) -> None:
    cols = [a.split("=", 1) for a in args]
    data = {name: errors_and_elevations(p) for name, p in cols}
    print("| true elevation (deg) | " + " | ".join(f"{n}: n | {n}: Acc_pi/6" for n in data) + " |")
    print("|---|" + "---|---|" * len(data))
    for lo, hi in BANDS:
        row = [f"[{lo}, {hi})"]
        for e, el in data.values():
            m = (el >= lo) & (el < hi)
            row += [str(int(m.sum())), f"{100 * (e[m] < 30).mean():.1f}%" if m.any() else "-"]
        print("| " + " | ".join(row) + " |")
    row = ["all"]
    for e, _ in data.values():
        row += [str(len(e)), f"{100 * (e < 30).mean():.1f}%"]
    print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])

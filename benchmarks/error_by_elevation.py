"""Acc_pi/6 by true camera elevation, from the per-sample records of `pfs eval synthetic` and
`pfs eval bop` reports (report.json), as a markdown table:

    .venv/bin/python benchmarks/error_by_elevation.py NAME=REPORT.json [NAME=REPORT.json ...]
"""

import json
import sys

import numpy as np

BANDS = [(-90, 0), (0, 15), (15, 30), (30, 45), (45, 60), (60, 90)]


def errors_and_elevations(report: dict):
    """(rotation errors, true elevations) of a parsed report: synthetic (``samples``) or bop (``instances``)."""
    if "samples" in report:  # pfs eval synthetic
        return (np.array([s["err_deg"] for s in report["samples"]]),
                np.array([s["true_deg"][1] for s in report["samples"]]))
    inst = report["instances"]  # pfs eval bop
    return (np.array([r["errors"]["rot_deg"] for r in inst]),
            np.array([r["gt"]["viewpoint"]["elevation"] for r in inst]))


def table_lines(reports: dict[str, dict]) -> list[str]:
    """Markdown table: per elevation band and report, n and Acc_pi/6."""
    data = {name: errors_and_elevations(r) for name, r in reports.items()}
    lines = ["| true elevation (deg) | " + " | ".join(f"{n}: n | {n}: Acc_pi/6" for n in data) + " |",
             "|---|" + "---|---|" * len(data)]
    for lo, hi in BANDS:
        row = [f"[{lo}, {hi})"]
        for e, el in data.values():
            m = (el >= lo) & (el < hi)
            row += [str(int(m.sum())), f"{100 * (e[m] < 30).mean():.1f}%" if m.any() else "-"]
        lines.append("| " + " | ".join(row) + " |")
    row = ["all"]
    for e, _ in data.values():
        row += [str(len(e)), f"{100 * (e < 30).mean():.1f}%"]
    lines.append("| " + " | ".join(row) + " |")
    return lines


if __name__ == "__main__":
    reports = {}
    for arg in sys.argv[1:]:
        name, path = arg.split("=", 1)
        with open(path) as f:
            reports[name] = json.load(f)
    print("\n".join(table_lines(reports)))

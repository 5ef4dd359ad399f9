"""Ship a trained run's weights as the package default, with the measured metrics in its manifest.

    python benchmarks/ship_weights.py RUN_DIR/weights/pfs-mv-default.pt [--note TEXT]

Copies the .pt into pfs_cli/assets/weights/ and writes its manifest there: the run's manifest
(provenance, config, validation metrics) plus the novel-object and lmo-dev results read from
benchmarks/results/accuracy/ (written by make_accuracy_md.py), so no number is typed by hand.
Run it after make_accuracy_md.py, on results produced with these same weights (checked by sha256).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RES = ROOT / "benchmarks" / "results" / "accuracy"
ASSETS = ROOT / "pfs_cli" / "assets" / "weights"


def _overall(name: str) -> dict | None:
    p = RES / f"synthetic-{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("weights", type=Path)
    ap.add_argument("--note", default="")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from pfs_cli.io import file_sha256

    src_manifest = json.loads(a.weights.with_suffix(".json").read_text())
    sha = file_sha256(a.weights)
    if sha != src_manifest["sha256"]:
        sys.exit(f"{a.weights}: sha256 does not match its manifest")
    mv = _overall("mv")
    if mv is None or mv["weights"]["sha256"] != sha:
        sys.exit("benchmarks/results/accuracy/synthetic-mv.json was not made with these weights: "
                 "run benchmarks/run_accuracy.sh and make_accuracy_md.py first")
    lmo = json.loads((RES / "lmo-dev.json").read_text())
    metrics = dict(src_manifest.get("metrics") or {})
    syn = {"testset": f"{mv['testset']['n_meshes']} held-out meshes, {mv['testset']['n_samples']} samples, "
                      f"seed {mv['testset']['seed']} (pfs data build-testset)",
           "acc_pi6": mv["overall"]["acc_pi6"], "median_err_deg": mv["overall"]["median_err_deg"],
           "tta": bool(mv.get("tta", False))}
    for key, name in (("no_tta", "mv-no-tta"), ("random_shape", "mv-random-shape"), ("baseline", "baseline"),
                      ("pc", "pc")):
        r = _overall(name)
        if r is not None:
            syn[f"{key}_acc_pi6"] = r["overall"]["acc_pi6"]
            syn[f"{key}_median_err_deg"] = r["overall"]["median_err_deg"]
    metrics["synthetic_novel"] = syn
    metrics["lmo_dev"] = {"objects": [1, 6, 8, 10], "min_visib": 0.8, "box": "gt_visib",
                          "n_instances": lmo["n_instances"], "acc_pi6": lmo["acc_pi6"],
                          "median_err_deg": lmo["median_err_deg"], "add_01d": lmo["add_01d"],
                          "tta": lmo.get("tta"), "tta_passes": lmo.get("tta_passes"),
                          "crop_context": lmo.get("crop_context")}
    if a.note:
        metrics["note"] = a.note
    name = src_manifest["name"]
    dst = ASSETS / f"{name}.pt"
    shutil.copyfile(a.weights, dst)
    out = {**src_manifest, "weights_file": dst.name, "metrics": metrics}
    (ASSETS / f"{name}.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"shipped {dst} ({dst.stat().st_size / 1e6:.1f} MB, sha256 {sha[:16]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

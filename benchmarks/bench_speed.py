"""Speed benchmarks of the CLI (issues 2 and 3). Writes benchmarks/results/speed.json.

    .venv/bin/python benchmarks/bench_speed.py [--repeats 5] [--images 200]
    .venv/bin/python benchmarks/bench_speed.py --shipped [--repeats 3] [--images 100]

Every number is the median of ``--repeats`` runs of a fresh process (wall clock, this
machine, whatever else runs on it: the load average is recorded). Weights are random
init at the CPU-default and the paper's sizes: speed does not depend on the values.
``--shipped`` times the shipped default weights instead (or ``--weights FILE``), with and
without test-time augmentation, and writes benchmarks/results/speed-shipped.json (or ``--out``).
The cold one-photo predict is timed with the default refinement and with ``--no-refine``; the
folder runs, the throughput mode, with ``--no-refine``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PY = sys.executable
PFS = [PY, "-m", "pfs_cli"]
SAMPLES = ROOT / "samples"


def timed(cmd, env=None) -> tuple[float, str]:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t0
    if res.returncode not in (0,):
        raise RuntimeError(f"{cmd} failed: {res.stderr[-500:]}")
    return dt, res.stdout + res.stderr


def median_of(cmd, n, env=None) -> dict:
    times = [timed(cmd, env)[0] for _ in range(n)]
    return {"median_s": round(statistics.median(times), 3), "runs_s": [round(t, 3) for t in times]}


def median_inprocess(args, n) -> dict:
    """Median seconds of a command run in a process whose imports are already done."""
    times = []
    for _ in range(n):
        _, out = timed([PY, str(ROOT / "benchmarks" / "inprocess.py"), *args])
        times.append(float(re.search(r"INPROCESS_SECONDS ([0-9.]+)", out).group(1)))
    return {"median_s": round(statistics.median(times), 3), "runs_s": [round(t, 3) for t in times]}


def python_startup(n) -> float:
    return median_of([PY, "-c", "pass"], n)["median_s"]


def big_mesh(path: Path) -> int:
    import trimesh

    parts = [trimesh.creation.icosphere(subdivisions=6, radius=1.0)]  # 81,920 faces
    cyl = trimesh.creation.cylinder(radius=0.3, height=2.5, sections=2400)  # ~9,600 faces
    cyl.apply_translation([1.2, 0, 0])
    parts.append(cyl)
    box = trimesh.creation.icosphere(subdivisions=5, radius=0.5)  # 20,480 faces
    box.apply_translation([0, 1.3, 0.4])
    parts.append(box)
    m = trimesh.util.concatenate(parts)
    m.export(path)
    return len(m.faces)


def peak_rss_mb(cmd) -> float:
    res = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr)
    return round(int(m.group(1)) / 1024, 1) if m else float("nan")


def forward_gflops(config) -> float:
    """FLOPs of one query forward with a cached shape feature (2 FLOPs per multiply-add)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from pfs_cli.model import PoseNet

    model = PoseNet(config).eval()
    x = torch.zeros(1, 3, config.image_size_px, config.image_size_px)
    feat = torch.zeros(config.shape_feature_dim) if config.encoder != "none" else None
    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        model(x, feat)
    return fc.get_total_flops() / 1e9


def time_predictor(args, n, tmp, w, tta, config, photo, horse, mesh, folder, one) -> dict:
    """Cold predict, embed-shape of the 100k-face mesh and warm folder rates of one weights file."""
    r = {"gflops_per_image": round(forward_gflops(config), 3)}
    cold = PFS + ["predict", str(photo), str(horse), "--weights", str(w), tta, "--overlay-dir", str(tmp / "ov"),
                  "--out", str(tmp / "p.json")]
    # the default predict refines (render-and-compare); the folder runs below are the throughput mode, --no-refine
    r["cold_predict_with_overlay"] = median_of(cold, n)
    r["cold_predict_with_overlay_no_refine"] = median_of(cold + ["--no-refine"], n)
    es = ["embed-shape", str(mesh), "--out", str(tmp / "e.npz"), "--weights", str(w), tta]
    r["embed_shape_100k"] = median_of(PFS + es, n)
    r["embed_shape_100k_inprocess"] = median_inprocess(es, n)
    emb = tmp / "horse.npz"
    timed(PFS + ["embed-shape", str(horse), "--out", str(emb), "--weights", str(w), tta])
    for prec in ("--fp32", "--bf16"):
        base = PFS + ["predict", "--weights", str(w), prec, tta, "--no-refine"]
        t_one = median_of(base + [str(one), str(emb), "--out", str(tmp / "o.jsonl")], n)
        t_all = median_of(base + [str(folder), str(emb), "--out", str(tmp / "a.jsonl")], max(1, n // 2))
        warm = (t_all["median_s"] - t_one["median_s"]) / (args.images - 1)
        r[f"folder{prec}"] = {"one_image_s": t_one, f"{args.images}_images_s": t_all, "warm_images_per_s": round(1 / warm, 1)}
    r["peak_rss_mb_predict_folder"] = peak_rss_mb(PFS + ["predict", str(folder), str(emb), "--weights", str(w), tta,
                                                         "--no-refine", "--out", str(tmp / "m.jsonl")])
    return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--shipped", action="store_true", help="time the shipped default weights, TTA on and off")
    ap.add_argument("--weights", default=None, help="with --shipped: time this weights file instead of the default")
    ap.add_argument("--out", default=None, help="the result file (default: benchmarks/results/speed[-shipped].json)")
    args = ap.parse_args()
    n = args.repeats
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    out: dict = {"machine": f"{os.cpu_count()} cores", "load_average_at_start": os.getloadavg(), "repeats": n}
    tmp = Path(tempfile.mkdtemp(prefix="pfs-bench-"))
    try:
        if args.shipped:
            from pfs_cli.weights import DEFAULT_WEIGHTS_NAME, load_weights

            name = args.weights or DEFAULT_WEIGHTS_NAME
            configs = {"shipped": load_weights(name).config}
            weights = {"shipped": name}
            out["weights"] = load_weights(name).id.as_dict()
        else:
            configs = {"cpu-default": ModelConfig.cpu_default(), "paper-224": ModelConfig.paper()}
            weights = {k: make_random_weights(tmp / f"{k}.pt", c, name=k) for k, c in configs.items()}
        startup = python_startup(n)
        out["python_startup_s"] = startup
        out["help"] = median_of(PFS + ["--help"], n)
        mesh = tmp / "big.obj"
        out["big_mesh_faces"] = big_mesh(mesh)
        rv = ["render-views", str(mesh), "--out", str(tmp / "views"), "--size", "224"]
        out["render_views_100k_224"] = median_of(PFS + rv, n)
        out["render_views_100k_224_inprocess"] = median_inprocess(rv, n)
        photo, horse = SAMPLES / "photos" / "horse_00.jpg", SAMPLES / "horse.obj"
        folder = tmp / "photos"
        folder.mkdir()
        for i in range(args.images):
            shutil.copy(SAMPLES / "photos" / f"horse_{i % 4:02d}.jpg", folder / f"img_{i:04d}.jpg")
        one = tmp / "one"
        one.mkdir()
        shutil.copy(photo, one / "img.jpg")
        for name, w in weights.items():
            for tta in (("--tta", "--no-tta") if args.shipped else ("--tta",)):
                key = f"{name}{'' if tta == '--tta' else '-no-tta'}"
                out[key] = time_predictor(args, n, tmp, w, tta, configs[name], photo, horse, mesh, folder, one)
        out["load_average_at_end"] = os.getloadavg()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    dest = Path(args.out) if args.out else ROOT / "benchmarks" / "results" / ("speed-shipped.json" if args.shipped else "speed.json")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

"""Speed of the refinement with the template bank against the code before it (issue 27), side by side.

    git worktree add /tmp/pfs-old 4beacd6          # the code before the template bank
    .venv/bin/python benchmarks/bench_refine_speed.py --old /tmp/pfs-old [--repeats 3] [--photos 24] [--huge]

Runs, in one process after another and interleaved (old, new, new --no-refine --no-tta, old, ...), fresh
processes of ``pfs`` from this checkout and from ``--old`` (its own pfs_cli on PYTHONPATH, the same venv):
- the cold one-photo predict of the sample horse (defaults: TTA, refinement, overlay), and of a 102k-face mesh
  (``bench_speed.big_mesh``) with the same photo and box (the pose does not matter for the time);
- ``embed-shape`` of the 102k-face mesh (and with ``--huge`` a 1.3M-face one): seconds, file size, peak memory;
- the warm folder rate with a cached embedding, refinement on: (T(N photos) - T(1 photo)) / (N - 1).
Writes benchmarks/results/speed-refine.json (medians and every run, the CPU model, the load average).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_speed import big_mesh  # noqa: E402

PY = sys.executable
PHOTO = ROOT / "samples" / "photos" / "horse_00.jpg"
BOX = "206,157,153,203"


def run(code: Path, args: list[str]) -> dict:
    """One fresh ``python -m pfs_cli ARGS`` of the checkout ``code``: wall seconds and peak RSS (MB)."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    t0 = time.perf_counter()
    res = subprocess.run(["/usr/bin/time", "-f", "%M", PY, "-m", "pfs_cli", *args], capture_output=True, text=True,
                         env=env, cwd=code)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{code}: pfs {' '.join(args)} failed: {res.stderr[-600:]}")
    return {"s": round(dt, 3), "peak_mb": round(int(res.stderr.strip().splitlines()[-1]) / 1024, 1)}


def summary(runs: list[dict]) -> dict:
    return {"median_s": round(statistics.median(r["s"] for r in runs), 3), "runs_s": [r["s"] for r in runs],
            "peak_mb": max(r["peak_mb"] for r in runs)}


def cpu_model() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")


def huge_mesh(path: Path) -> int:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=8)  # 1,310,720 faces
    m.vertices[:, 2] *= 0.6
    m.export(path)
    return len(m.faces)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", type=Path, required=True, help="a checkout of the code to compare with")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--photos", type=int, default=24, help="photos in the warm folder run")
    ap.add_argument("--huge", action="store_true", help="also embed a 1.3M-face mesh")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "speed-refine.json")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="pfs-refine-speed-"))
    new, old = ROOT, args.old.resolve()
    out: dict = {"cpu": cpu_model(), "cores": os.cpu_count(), "load_average_at_start": os.getloadavg(),
                 "old": str(old), "repeats": args.repeats}
    try:
        big = tmp / "big.obj"
        out["big_mesh_faces"] = big_mesh(big)
        horse = ROOT / "samples" / "horse.obj"
        cold: dict = {}
        for _ in range(args.repeats):
            for mesh_name, mesh in (("horse", horse), ("big", big)):
                base = ["predict", str(PHOTO), str(mesh), "--bbox", BOX, "--overlay-dir", str(tmp / "ov")]
                for key, code, extra in (("old", old, []), ("new", new, []),
                                         ("new --no-refine --no-tta", new, ["--no-refine", "--no-tta"])):
                    r = run(code, base + extra + ["--out", str(tmp / "p.json")])
                    cold.setdefault(f"{mesh_name}: {key}", []).append(r)
        out["cold_predict"] = {k: summary(v) for k, v in cold.items()}
        embeds: dict = {}
        meshes = [("big", big)] + ([("huge", tmp / "huge.obj")] if args.huge else [])
        if args.huge:
            out["huge_mesh_faces"] = huge_mesh(tmp / "huge.obj")
        for name, mesh in meshes:
            for _ in range(args.repeats if name == "big" else 1):
                r = run(new, ["embed-shape", str(mesh), "--out", str(tmp / f"{name}.npz")])
                embeds.setdefault(name, []).append(r)
            out[f"embed_shape_{name}"] = {**summary(embeds[name]),
                                          "npz_mb": round((tmp / f"{name}.npz").stat().st_size / 2**20, 2)}
        # the warm folder: copies of the four sample photos, their boxes in a boxes file
        folder, one = tmp / "photos", tmp / "one"
        folder.mkdir()
        one.mkdir()
        boxes = {}
        for i in range(args.photos):
            src = ROOT / "samples" / "photos" / f"horse_{i % 4:02d}.jpg"
            shutil.copy(src, folder / f"p{i:03d}.jpg")
            boxes[f"p{i:03d}.jpg"] = json.loads(src.with_suffix(".json").read_text())["bbox"]
        shutil.copy(folder / "p000.jpg", one / "p000.jpg")
        (tmp / "boxes.json").write_text(json.dumps(boxes))
        warm: dict = {}
        for key, code in (("old", old), ("new", new)):
            emb = tmp / f"horse-{key}.npz"
            run(code, ["embed-shape", str(horse), "--out", str(emb)])
            for _ in range(max(1, args.repeats - 1)):
                base = ["predict", "--bbox", str(tmp / "boxes.json"), "--overwrite"]
                t1 = run(code, base + [str(one), str(emb), "--out", str(tmp / "o.jsonl")])["s"]
                tn = run(code, base + [str(folder), str(emb), "--out", str(tmp / "a.jsonl")])["s"]
                warm.setdefault(key, []).append(round((args.photos - 1) / (tn - t1), 2))
        out["warm_folder_refined_photos_per_s"] = {k: {"median": statistics.median(v), "runs": v} for k, v in warm.items()}
        out["load_average_at_end"] = os.getloadavg()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

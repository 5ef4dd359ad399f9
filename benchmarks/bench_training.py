"""Training-side benchmarks: cache build time / size, training samples/s (MV / PC / Baseline, bf16 / fp32).

    python benchmarks/bench_training.py cache --n 50 --out /work/cache/pfs-bench
    python benchmarks/bench_training.py speed --cache /work/cache/pfs-bench --repeats 3 --steps 8 --threads 1
    python benchmarks/bench_training.py bf16 --encoder mv --steps 100
    python benchmarks/bench_training.py model --repeats 3 --steps 6 --threads 1
    python benchmarks/bench_training.py data --n 100

Results are recorded in benchmarks/training.md. Manifests are taken from
``<corpora>/manifests/*.json`` (build them with pfs_cli.data.corpus_sources.build_corpora).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def subset_manifest(corpora_dir: Path, n: int, out: Path) -> Path:
    """About n meshes, spread evenly over the manifests' train splits (every k-th entry)."""
    from pfs_cli.data.corpora import Manifest, load_manifest, write_manifest

    mans = sorted((corpora_dir / "manifests").glob("*.json"))
    per = max(1, n // len(mans))
    entries = []
    for m in mans:
        es = [e for e in load_manifest(m).entries if e.split == "train"]
        step = max(1, len(es) // per)
        entries += es[::step][:per]
    return write_manifest(Manifest("bench", entries[:n]), out / "bench_manifest.json")


def bench_cache(args) -> dict:
    from pfs_cli.data.cache import CacheConfig
    from pfs_cli.data.cache_build import build_cache

    out = Path(args.out)
    man = subset_manifest(Path(args.corpora), args.n, out)
    t0 = time.perf_counter()
    rep = build_cache([man], out / "cache", CacheConfig(), workers=args.workers, progress=False)
    wall = time.perf_counter() - t0
    files = list((out / "cache" / "samples").glob("*.npz"))
    size = sum(p.stat().st_size for p in files)
    res = {"meshes": len(files), "built_now": rep.done, "failed": rep.failed, "wall_s": wall,
           "s_per_1000_meshes": wall / max(1, rep.done) * 1000, "bytes_per_mesh": size / max(1, len(files)),
           "gb_per_1000_meshes": size / max(1, len(files)) * 1000 / 1e9, "workers": args.workers}
    print(json.dumps(res, indent=1))
    return res


def _bench_cache(args):
    """Set the torch threads of a benchmark; return (cache folder, its manifests)."""
    import torch

    torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    return cache, [str(p) for p in sorted(cache.glob("*manifest*.json"))]


def bench_speed(args) -> dict:

    from pfs_cli.train import TrainConfig, train

    cache, man = _bench_cache(args)
    rates: dict[str, list[float]] = {}
    loads: dict[str, list[float]] = {}
    cpu_rates: dict[str, list[float]] = {}
    for r in range(args.repeats):  # interleaved, so that load changes on the shared machine hit all alike
        for enc in args.encoders:
            for bf16 in (True, False):
                key = f"{enc}-{'bf16' if bf16 else 'fp32'}"
                run_dir = Path(f"/tmp/pfs-bench-run-{key}-{r}")
                shutil.rmtree(run_dir, ignore_errors=True)
                cfg = TrainConfig(cache_dir=str(cache / "cache"), manifests=man, encoder=enc, bf16=bf16,
                                  steps=args.steps, batch_size=args.batch, num_workers=args.workers, val_every=0,
                                  run_dir=str(run_dir), seed=r, train_splits=["train"], val_splits=[],
                                  checkpoint_minutes=1e9, export=False, live=False,
                                  realism_schedule=[[0.0, args.realism]])
                out = train(cfg)
                rates.setdefault(key, []).append(out["samples_per_s_steady"])
                cpu_rates.setdefault(key, []).append(out["samples_per_cpu_s_steady"])
                loads.setdefault(key, []).append(os.getloadavg()[0])
                print(key, r, round(out["samples_per_s_steady"], 2), round(out["samples_per_cpu_s_steady"], 2),
                      "load", os.getloadavg()[0], flush=True)
    results = {k: {"median_samples_per_s": statistics.median(v), "median_samples_per_cpu_s":
                   statistics.median(cpu_rates[k]), "runs": v, "cpu_runs": cpu_rates[k], "load_1min": loads[k]}
               for k, v in rates.items()}
    print(json.dumps(results, indent=1))
    return results


def bench_bf16_quality(args) -> dict:
    """Same seed, data and steps in bf16 and fp32: do the loss curves agree?"""
    import numpy as np

    from pfs_cli.train import TrainConfig, train

    cache, man = _bench_cache(args)
    curves = {}
    for bf16 in (True, False):
        run_dir = Path(f"/tmp/pfs-bench-bf16q-{bf16}")
        shutil.rmtree(run_dir, ignore_errors=True)
        cfg = TrainConfig(cache_dir=str(cache / "cache"), manifests=man, encoder=args.encoder, bf16=bf16,
                          steps=args.steps, batch_size=16, num_workers=1, val_every=0, run_dir=str(run_dir),
                          train_splits=["train"], val_splits=[], export=False, live=False, lr_drop_fraction=1.0,
                          realism_schedule=[[0.0, args.realism]], log_every=10)
        curves["bf16" if bf16 else "fp32"] = train(cfg)["losses"]
    w = 10
    res = {k: [float(np.mean(v[i:i + w])) for i in range(0, len(v), w)] for k, v in curves.items()}
    print(json.dumps({"encoder": args.encoder, "steps": args.steps, "loss_per_10_steps": res}, indent=1))
    return res


def bench_model(args) -> dict:
    """Train steps on random tensors (no data loading): the model's own samples/s, per CPU second."""
    import torch

    from pfs_cli.model import ModelConfig, PoseNet, autocast_context, pose_loss, targets_from_angles

    torch.set_num_threads(args.threads)
    res: dict[str, list[float]] = {}
    for r in range(args.repeats):
        for enc in args.encoders:
            for bf16 in (True, False):
                torch.manual_seed(r)
                mc = ModelConfig(encoder=enc)
                m = PoseNet(mc).to(memory_format=torch.channels_last)
                opt = torch.optim.Adam(m.parameters(), 1e-4)
                b = args.batch
                x = torch.rand(b, 3, mc.image_size_px, mc.image_size_px)
                shape = {"mv": torch.rand(b, mc.n_views, 3, mc.view_size_px, mc.view_size_px),
                         "pc": torch.rand(b, 3, mc.n_points), "none": None}[enc]
                t = targets_from_angles(torch.rand(b) * 360, torch.rand(b) * 60 - 10, torch.rand(b) * 20 - 10)
                cpu = []
                for _ in range(args.steps):
                    c0 = time.process_time()
                    with autocast_context("cpu", bf16):
                        out = m(x, shape=shape)
                    loss, _ = pose_loss(out, t)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    cpu.append(time.process_time() - c0)
                key = f"{enc}-{'bf16' if bf16 else 'fp32'}"
                rate = b * (len(cpu) - 2) / sum(cpu[2:])
                res.setdefault(key, []).append(rate)
                print(key, r, round(rate, 2), flush=True)
    out = {k: {"median_samples_per_cpu_s": statistics.median(v), "runs": v} for k, v in res.items()}
    print(json.dumps(out, indent=1))
    return out


def bench_data(args) -> dict:
    """SampleDataset composition speed per curriculum level (one process, CPU seconds)."""
    from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
    from pfs_cli.model import ModelConfig

    cache = Path(args.cache)
    items = cache_items(cache / "cache", sorted(cache.glob("*manifest*.json")), ("train",))
    out = {}
    for enc in ("mv", "none"):
        for level in (0, 1, 2):
            ds = SampleDataset(items, ModelConfig(encoder=enc), AugmentConfig(realism=level), seed=0, length=10**6)
            for k in range(20):  # warm the file cache
                ds[k]
            c0 = time.process_time()
            n = args.n
            for k in range(1000, 1000 + n):
                ds[k]
            out[f"{enc}-level{level}"] = n / (time.process_time() - c0)
            print(f"{enc}-level{level}", round(out[f"{enc}-level{level}"], 1), "samples/cpu-s", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cache")
    c.add_argument("--n", type=int, default=50)
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--corpora", default="/work/cache/pfs")
    c.add_argument("--out", default="/work/cache/pfs-bench")
    s = sub.add_parser("speed")
    s.add_argument("--cache", default="/work/cache/pfs-bench")
    s.add_argument("--encoders", nargs="+", default=["mv", "pc", "none"])
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--steps", type=int, default=6)
    s.add_argument("--batch", type=int, default=16)
    s.add_argument("--workers", type=int, default=0)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--realism", type=float, default=2.0)
    q = sub.add_parser("bf16")
    q.add_argument("--cache", default="/work/cache/pfs-bench")
    q.add_argument("--encoder", default="mv")
    q.add_argument("--steps", type=int, default=100)
    q.add_argument("--realism", type=float, default=0.0)
    q.add_argument("--threads", type=int, default=1)
    mb = sub.add_parser("model")
    mb.add_argument("--encoders", nargs="+", default=["mv", "pc", "none"])
    mb.add_argument("--repeats", type=int, default=3)
    mb.add_argument("--steps", type=int, default=6)
    mb.add_argument("--batch", type=int, default=16)
    mb.add_argument("--threads", type=int, default=1)
    d = sub.add_parser("data")
    d.add_argument("--cache", default="/work/cache/pfs-bench")
    d.add_argument("--n", type=int, default=100)
    args = ap.parse_args()
    {"cache": bench_cache, "speed": bench_speed, "bf16": bench_bf16_quality, "model": bench_model,
     "data": bench_data}[args.cmd](args)


if __name__ == "__main__":
    main()

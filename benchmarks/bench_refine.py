"""Time render-and-compare refinement per image, in-process, side by side with other searches.

    python benchmarks/bench_refine.py --repeats 5 [--photos 00,01,02,03] [--threads 2]

For each sample horse photo (ground-truth box and intrinsics from its JSON, as `pfs predict --bbox
--intrinsics`) and each search, times `Predictor.predict` on one image with the shape embedding
made beforehand, so the seconds are the network (8-pass TTA) plus the refinement. Searches, interleaved
in each repeat so that load changes hit all alike:

* ``default``: the shipped refinement (three starts, the network's prior, then the comparator's polish);
* ``no-comparator``: the same search without the comparator's polish (session 10's default);
* ``session8``: the session-8 search (network and flip starts, the scores alone, no comparator);
* ``default-bf16``: the default with `--bf16` (bf16 autocast for the network, the features and the comparator);
* ``none``: `--no-refine`.

Prints one JSON object: per search the median seconds per image over photos x repeats, the median
renders, and the rotation error against each photo's ground truth (the same for every repeat).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--photos", default="00,01,02,03")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    from pfs_cli.camera import Intrinsics
    from pfs_cli.images import load_image
    from pfs_cli.mesh import load_mesh
    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation
    from pfs_cli.predict import Predictor
    from pfs_cli.predict.refine import RefineConfig

    mesh = load_mesh(ROOT / "samples" / "horse.obj")
    searches = {"no-comparator": RefineConfig(), "session8": RefineConfig(alternative_starts=0, prior_weight=0.0)}
    pred = {"none": Predictor(None, refine=False), "default": Predictor(None)}
    for name, cfg in searches.items():  # Refiners without the comparator
        p = Predictor(None)
        # Predictor.refiner is built on first use from these public attributes
        p.refine_config, p.comparator, p.comparator_sha256 = cfg, None, None
        assert p.refiner.cfg is cfg and p.refiner.comparator is None
        pred[name] = p
    pred["default-bf16"] = Predictor(None, bf16=True)
    emb = pred["none"].embed_mesh(mesh)
    photos = []
    for k in a.photos.split(","):
        gt = json.loads((ROOT / "samples" / "photos" / f"horse_{k}.json").read_text())
        photos.append((k, load_image(ROOT / "samples" / "photos" / f"horse_{k}.jpg"), gt))
    secs = {n: [] for n in pred}
    renders = {n: [] for n in pred}
    errs = {n: {} for n in pred}
    for _ in range(a.repeats):
        for k, img, gt in photos:
            for name, p in pred.items():
                t0 = time.perf_counter()
                est = p.predict([img], [gt["bbox"]], emb, [Intrinsics(**gt["intrinsics"])], top_k=1)[0]
                secs[name].append(time.perf_counter() - t0)
                if est.refinement:
                    renders[name].append(est.refinement["renders"])
                errs[name][k] = round(geodesic_error_deg(viewpoint_to_rotation(est.viewpoint),
                                                         viewpoint_to_rotation(Viewpoint.from_dict(gt["viewpoint"]))), 1)
    out = {"threads": a.threads, "repeats": a.repeats, "photos": a.photos.split(","),
           "load_average_at_end": list(np.round(__import__("os").getloadavg(), 2))}
    for name in pred:
        out[name] = {"median_s": round(statistics.median(secs[name]), 3),
                     "min_s": round(min(secs[name]), 3), "max_s": round(max(secs[name]), 3),
                     "median_renders": statistics.median(renders[name]) if renders[name] else 0,
                     "err_deg": errs[name]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

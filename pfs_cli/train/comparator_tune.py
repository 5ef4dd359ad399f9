"""Fine-tuning the refinement's comparator on the ranking tuples, and the whole ``pfs train-comparator`` run
(tuples -> fine-tuning -> a weight set; the run folder and the recipe: :mod:`pfs_cli.train.comparator`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from pfs_cli.io import append_jsonl, copy_atomic, torch_save_atomic, write_text_atomic

from .comparator import RENDERS_PER_TUPLE, ComparatorConfig, ComparatorTrainError, make_tuples


# ---------------------------------------------------------------- fine-tuning


def ranking_metrics(scores, angles) -> dict:
    """How well scores [N, 19] rank a tuple's renders (angles [N, 19] from the truth, 0 = the truth)."""
    j = scores.argmax(1)
    top = angles.gather(1, j[:, None])[:, 0]
    out = {"top1_gt": float((top == 0).float().mean()), "top_within_5": float((top <= 5).float().mean()),
           "mean_top_angle": float(top.clamp(max=40).mean())}
    for d in (1.25, 2.5, 5.0, 10.0, 20.0, 180.0):  # the truth against each perturbation size
        m = angles == d
        out[f"gt>{d:g}"] = float((scores[:, :1] > scores)[m].float().mean()) if bool(m.any()) else float("nan")
    return {k: (None if math.isnan(v) else round(v, 4)) for k, v in out.items()}


CHECKPOINT_KEYS = ("epoch", "top", "opt", "log_scale", "rng", "best", "history")


def read_checkpoint(path: Path) -> dict:
    """A comparator run's ``checkpoint.pt``: tensors, numbers, strings and containers only.

    Loaded with ``weights_only=True`` (:func:`pfs_cli.weight_files.load_tensor_file`): a file holding
    any other Python object is refused with one line naming it, and nothing in it runs.
    """
    from pfs_cli.weight_files import load_tensor_file

    ck = load_tensor_file(path)
    if not isinstance(ck, dict) or not set(CHECKPOINT_KEYS) <= set(ck):
        raise ComparatorTrainError(f"{path}: not a comparator training checkpoint (expected "
                                      f"{', '.join(CHECKPOINT_KEYS)}); use a new --run-dir")
    return ck


def _frozen_maps(comparator, encoder, files, batch: int = 64):
    """The frozen part's maps [N, 20, C, h, w] (fp16) of each tuple's query (index 0) and renders, and the
    renders' angles [N, 19]."""
    import torch

    M, A = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as d:
            imgs = np.concatenate([d["qimg"][:, None], d["rimg"]], 1)
            ang = d["ang"]
        n = len(imgs)
        flat = torch.from_numpy(imgs.reshape(-1, 1, *imgs.shape[-2:]))
        out = []
        with torch.inference_mode():
            for i in range(0, len(flat), batch):
                x = encoder.trunk_input_from_grey(flat[i:i + batch].float() / 255.0)
                out.append(comparator.bottom(encoder, x.contiguous(memory_format=torch.channels_last)).half()
                           .contiguous())
        m = torch.cat(out)
        M.append(m.view(n, 1 + RENDERS_PER_TUPLE, *m.shape[1:]))
        A.append(torch.from_numpy(ang))
    return torch.cat(M), torch.cat(A)


def _scores(comparator, encoder, maps):
    import torch

    n, k = maps.shape[:2]
    f = comparator.head(encoder, maps.flatten(0, 1).float()).view(n, k, -1)
    return torch.einsum("nd,nkd->nk", f[:, 0], f[:, 1:])


def _eval_scores(comparator, encoder, maps, batch: int = 100):
    import torch

    with torch.inference_mode():
        return torch.cat([_scores(comparator, encoder, maps[i:i + batch]) for i in range(0, len(maps), batch)])


def fine_tune(cfg: ComparatorConfig, train_files, val_files, log=print):
    """Fine-tune the copies (resumable from ``checkpoint.pt``). Returns (comparator with the best epoch's
    copies, its summary)."""
    import torch
    import torch.nn.functional as F

    from pfs_cli.model.encoders import MatchComparator
    from pfs_cli.weights import load_weights

    run = Path(cfg.run_dir)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = load_weights(cfg.weights).model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    enc = model.match_encoder
    enc.net.to(memory_format=torch.channels_last)
    comp = MatchComparator.from_match_encoder(enc, cfg.first_block).eval()  # batch norm stays in eval mode
    t0 = time.time()
    Mt, At = _frozen_maps(comp, enc, train_files)
    Mv, Av = _frozen_maps(comp, enc, val_files)
    log(f"frozen maps: {len(Mt)} training and {len(Mv)} validation tuples, {time.time() - t0:.0f} s")
    start_metrics = ranking_metrics(_eval_scores(comp, enc, Mv), Av)
    params = list(comp.top.parameters())
    for p in params:
        p.requires_grad_(True)
    log_scale = torch.nn.Parameter(torch.tensor(3.0))
    opt = torch.optim.Adam(params + [log_scale], lr=cfg.lr)
    ckpt_path = run / "checkpoint.pt"
    first_epoch, best, history = 0, None, []
    if ckpt_path.is_file():
        ck = read_checkpoint(ckpt_path)
        comp.top.load_state_dict(ck["top"])
        opt.load_state_dict(ck["opt"])
        with torch.no_grad():
            log_scale.copy_(ck["log_scale"])
        torch.set_rng_state(ck["rng"])
        first_epoch, best, history = ck["epoch"] + 1, ck["best"], ck["history"]
        log(f"resumed after epoch {ck['epoch']}")
    target = F.softmax(-At / cfg.tau_deg, dim=1)
    n, k = len(Mt), cfg.renders_per_step
    for ep in range(first_epoch, cfg.epochs):
        perm = torch.randperm(n)
        total, t1 = 0.0, time.time()
        for i in range(0, max(n - cfg.batch_size + 1, 1), cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            M, T = Mt[idx], target[idx]
            if k < RENDERS_PER_TUPLE:  # the query, the truth and a random subset of the other renders
                keep = torch.cat([torch.zeros(1, dtype=torch.long),
                                  1 + torch.randperm(RENDERS_PER_TUPLE - 1)[:k - 1]]).sort().values
                M, T = M[:, torch.cat([torch.zeros(1, dtype=torch.long), keep + 1])], T[:, keep]
                T = T / T.sum(1, keepdim=True)
            loss = -(T * F.log_softmax(_scores(comp, enc, M) * log_scale.exp(), 1)).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        m = ranking_metrics(_eval_scores(comp, enc, Mv), Av)
        rec = {"epoch": ep, "loss": round(total / n, 5), "seconds": round(time.time() - t1, 1), "val": m}
        history.append(rec)
        append_jsonl(run / "log.jsonl", rec)
        log(f"epoch {ep}: loss {rec['loss']:.4f}, validation truth > 10 deg {m['gt>10']}, "
            f"mean top angle {m['mean_top_angle']} deg ({rec['seconds']:.0f} s)")
        if best is None or m["mean_top_angle"] < best["mean_top_angle"]:
            best = {"epoch": ep, "mean_top_angle": m["mean_top_angle"],
                    "top": {kk: v.detach().clone() for kk, v in comp.top.state_dict().items()}}
        torch_save_atomic({"epoch": ep, "top": comp.top.state_dict(), "opt": opt.state_dict(),
                            "log_scale": log_scale.detach(), "rng": torch.get_rng_state(), "best": best,
                            "history": history}, ckpt_path)
    comp.top.load_state_dict(best["top"])
    summary = {"best_epoch": best["epoch"], "history": history, "start": start_metrics,
               "trained": history[best["epoch"]]["val"], "train_tuples": len(Mt), "val_tuples": len(Mv)}
    return comp.eval(), summary


# ---------------------------------------------------------------- the whole run


def _check_setup(cfg: ComparatorConfig):
    from pfs_cli.data.dataset import cache_items
    from pfs_cli.predict.refine import can_refine
    from pfs_cli.weights import WeightsError, load_weights, resolve_weights

    try:
        src = resolve_weights(cfg.weights)
        model = load_weights(src).model
    except WeightsError as e:
        raise ComparatorTrainError(str(e)) from None
    if not can_refine(model.config):
        raise ComparatorTrainError(f"{src}: the network has no EfficientNet match encoder (match_encoder "
                                   "'effnet_lite0'), so it does not refine and needs no comparator")
    for m in cfg.manifests:
        if not Path(m).is_file():
            raise ComparatorTrainError(f"{m}: no such corpus manifest")
    if not Path(cfg.cache_dir, "cache.json").is_file():
        raise ComparatorTrainError(f"{cfg.cache_dir}: not a sample cache (no cache.json); build one with "
                                   "`pfs data build-cache`")
    for split in cfg.splits:
        if not cache_items(cfg.cache_dir, list(cfg.manifests), splits=(split,)):
            raise ComparatorTrainError(f"{cfg.cache_dir}: no cached meshes of the '{split}' split of the "
                                       "manifests; the comparator needs both training and validation meshes")
    return src


def train_comparator(cfg: ComparatorConfig, log=print) -> dict:
    """Tuples, fine-tuning and the weight set (see the module doc). Resumable: run it again with the same
    config and it goes on from the chunks and the epoch it finished."""
    from pfs_cli.io import file_sha256
    from pfs_cli.weights import CALIBRATION_KEY, COMPARATOR_KEY, manifest_path, read_manifest, save_comparator

    src = _check_setup(cfg)
    run = Path(cfg.run_dir)
    cfg_file = run / "config.json"
    if cfg_file.is_file():
        old = json.loads(cfg_file.read_text())
        if old != cfg.to_dict():
            diff = sorted(k for k in set(old) | set(cfg.to_dict()) if old.get(k) != cfg.to_dict().get(k))
            raise ComparatorTrainError(f"{run}: holds a run with another config ({', '.join(diff)} differ); "
                                       "use a new --run-dir, or the same options to resume")
    write_text_atomic(cfg_file, json.dumps(cfg.to_dict(), indent=2) + "\n")
    t0 = time.time()
    files = make_tuples(cfg, log)
    t_tuples = time.time() - t0
    train_files = [p for s, p in files if s == cfg.splits[0]]
    val_files = [p for s, p in files if s == cfg.splits[1]]
    comp, summary = fine_tune(cfg, train_files, val_files, log)
    # the weight set: a copy of the network and its manifest, the comparator beside it
    out = run / "weights" / src.name
    copy_atomic(src, out)
    manifest = read_manifest(src)
    manifest.pop(COMPARATOR_KEY, None)
    # the confidence calibration was fitted to the old comparator's scores: a new set has none until refitted
    manifest.pop(CALIBRATION_KEY, None)
    write_text_atomic(manifest_path(out), json.dumps(manifest, indent=2) + "\n")
    provenance = {
        "kind": "trained",
        "trainer": "pfs train-comparator",
        "config": cfg.to_dict(),
        "start_weights": {"file": src.name, "sha256": file_sha256(src)},
        "data": {"tuples": f"{summary['train_tuples']} '{cfg.splits[0]}'-split and {summary['val_tuples']} "
                           f"'{cfg.splits[1]}'-split tuples of the cache (benchmarks/trials.md, session 11)",
                 "per_tuple": "a training-style query (realism 2) and 19 grey renders: the truth, 2 random-axis "
                              "turns each of 1.25-30 deg, the azimuth flip and the flip turned by 10 deg"},
        "best_epoch": summary["best_epoch"],
        "seconds": {"tuples": round(t_tuples, 1), "total": round(time.time() - t0, 1)},
    }
    metrics = {"validation_tuples": {"start": summary["start"], "trained": summary["trained"]}}
    cpath = save_comparator(comp, out, provenance, metrics)
    result = {"weights": str(out), "comparator": str(cpath), "best_epoch": summary["best_epoch"],
              "validation_tuples": metrics["validation_tuples"], "seconds": provenance["seconds"]}
    write_text_atomic(run / "metrics.json", json.dumps(result, indent=2) + "\n")
    return result

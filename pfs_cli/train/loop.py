"""The training loop: checkpoints / resume, bf16 autocast, DDP, validation, export.

``train(config, resume=False)`` trains a :class:`pfs_cli.model.PoseNet` on the sample cache
(:mod:`pfs_cli.data.cache`) and writes a run folder::

    <run_dir>/config.json        the TrainConfig (and the ModelConfig it made)
    <run_dir>/log.jsonl          one JSON line per logged step / validation
    <run_dir>/checkpoint.pt      model + optimizer + step (atomic; every checkpoint_minutes and at the end)
    <run_dir>/metrics.json       final validation metrics and speed
    <run_dir>/weights/<name>.pt  exported weights + manifest (pfs_cli.weights.save_weights)

The samples of each step: :mod:`pfs_cli.train.stream`.

Multi-process: launch with ``torchrun --nproc_per_node N -m pfs_cli.train --config cfg.json``
(gloo on CPU, NCCL on GPU); ``batch_size`` stays the GLOBAL batch. Only rank 0 writes.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from pfs_cli.io import append_jsonl, torch_save_atomic, write_text_atomic
from pfs_cli.views import view_targets

from .config import TrainConfig, TrainError, check_folders, check_stage_options
from .init import init_imagenet, init_model_from
from .live import LiveDisplay
from .stream import (KeyedDataset, StreamSampler, batch_shape_input, cache_view_size, collate_samples, make_datasets,
                     train_ds_per_rank)
from .validation import evaluate_batches


def dist_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from the torchrun environment (1, 0, 0 without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def train(config: TrainConfig, resume: bool = False) -> dict:
    """Run (or with ``resume`` continue) a training run; returns a summary dict.

    Summary: ``step``, ``final_loss`` (mean of the last logged window), ``losses`` (per step, this
    process's view of the global loss), ``samples_per_s`` and ``samples_per_s_steady`` (after 2
    warm-up steps), ``val`` (last validation), ``weights`` (manifest path or None), ``run_dir``.
    """
    import torch

    from pfs_cli.model import PoseNet, autocast_context, pose_loss

    cfg = config
    check_folders(cfg)
    if cfg.batch_size < 1 or cfg.steps < 1:
        raise TrainError("batch_size and steps must be >= 1")
    world, rank, local = dist_env()
    if cfg.batch_size % world:
        raise TrainError(f"batch_size {cfg.batch_size} must be divisible by the {world} processes")
    dev_name = cfg.device
    if dev_name == "auto":
        dev_name = "cuda" if torch.cuda.is_available() else "cpu"
    if dev_name.startswith("cuda") and world > 1:
        dev_name = f"cuda:{local}"
    device = torch.device(dev_name)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    ddp = world > 1
    check_stage_options(cfg, ddp)
    if ddp and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")

    cc_view = cache_view_size(cfg)
    mcfg = cfg.model_config(cc_view)
    train_ds, val_ds, _ = make_datasets(cfg, mcfg)
    run = Path(cfg.run_dir)
    ckpt_path = run / "checkpoint.pt"
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = PoseNet(mcfg).to(device)
    if cfg.imagenet_init and not resume:
        n = init_imagenet(model)
        if rank == 0:
            run.mkdir(parents=True, exist_ok=True)
            append_jsonl(run / "log.jsonl", {"step": 0, "imagenet_init": n})
    if cfg.init_from and not resume:
        init_report = init_model_from(model, cfg.init_from, cfg.init_image_encoder_from_views)
        if rank == 0:
            run.mkdir(parents=True, exist_ok=True)
            append_jsonl(run / "log.jsonl", {"step": 0, "init": init_report})
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    frozen = [n for n, prm in model.named_parameters() if any(n.startswith(f) for f in cfg.freeze)]
    if cfg.freeze and not frozen:
        raise TrainError(f"freeze {cfg.freeze}: no parameter name starts with these prefixes")
    for n, prm in model.named_parameters():
        prm.requires_grad_(n not in frozen)
    opt = torch.optim.Adam([prm for prm in model.parameters() if prm.requires_grad], lr=cfg.lr,
                           weight_decay=cfg.weight_decay)

    def set_train_mode():
        model.train()
        for name, mod in model.named_modules():  # frozen parts keep their BatchNorm statistics
            if name and any((name + ".").startswith(f) for f in cfg.freeze):
                mod.eval()
            elif isinstance(mod, torch.nn.modules.batchnorm._BatchNorm) and any(
                    (name + ".").startswith(f) for f in cfg.bn_eval):
                mod.eval()
    start = 0
    if resume:
        if not ckpt_path.exists():
            raise TrainError(f"{ckpt_path}: no checkpoint to resume from; start without --resume")
        from pfs_cli.weight_files import load_tensor_file

        ck = load_tensor_file(ckpt_path, map_location=device)  # refuses Python objects, one line naming the file
        if not isinstance(ck, dict) or not {"config", "model", "optimizer", "step"} <= set(ck):
            raise TrainError(f"{ckpt_path}: not a pfs training checkpoint (expected config, model, optimizer, step); "
                             "use a new run folder")
        saved = json.loads(ck["config"])
        for k in ("encoder", "fusion", "resnet_width", "image_size_px", "model_overrides", "batch_size", "seed"):
            if saved.get(k) != getattr(cfg, k):
                raise TrainError(f"--resume with a different {k} ({saved.get(k)!r} -> {getattr(cfg, k)!r}); "
                                 "use a new run folder")
        model.load_state_dict(ck["model"], strict=True)
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
    elif ckpt_path.exists():
        raise TrainError(f"{run}: holds a run already; pass resume=True (--resume) or use a new run folder")
    if rank == 0:
        write_text_atomic(run / "config.json", json.dumps({"train": cfg.to_dict(), "model": mcfg.to_dict(),
                                                           "world_size": world}, indent=1))
    net = torch.nn.parallel.DistributedDataParallel(model) if ddp else model

    from torch.utils.data import DataLoader

    loader_kw = dict(batch_size=train_ds_per_rank(cfg, world), collate_fn=collate_samples, num_workers=cfg.num_workers)
    if cfg.num_workers > 0:
        loader_kw.update(multiprocessing_context="spawn", persistent_workers=False, prefetch_factor=4)
    loader = DataLoader(KeyedDataset(train_ds), sampler=StreamSampler(cfg, start, rank, world), **loader_kw)
    val_batches = None
    if val_ds is not None and rank == 0:
        val_batches = [collate_samples([val_ds[k] for k in range(i, min(i + 32, len(val_ds)))])
                       for i in range(0, len(val_ds), 32)]

    live = LiveDisplay(cfg, enabled=cfg.live and rank == 0 and sys.stdout.isatty())
    log_path = run / "log.jsonl"
    losses: list[float] = []
    aux_losses: list[float] = []  # the nearest-view term alone (aux_match_weight > 0)
    step_times: list[float] = []
    cpu_times: list[float] = []  # process CPU seconds per step (robust to other load on a shared machine)
    last_ckpt = time.time()
    t_start = time.time()
    val: dict = {}
    step = start

    def save_ckpt():
        if rank == 0:
            torch_save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                                "config": json.dumps(cfg.to_dict())}, ckpt_path)

    def validate():
        nonlocal val
        if val_batches:
            r = evaluate_batches(model, val_batches, device, cfg.bf16)
            val = {k: v for k, v in r.items() if k != "errors"}
            append_jsonl(log_path, {"step": step, "val": val, "time": time.time() - t_start})
            set_train_mode()

    set_train_mode()
    stopped_early = False
    with live:
        t_prev, c_prev = time.perf_counter(), time.process_time()
        for batch in loader:
            for g in opt.param_groups:
                g["lr"] = cfg.lr_at(step)
            targets = {k: batch[k].to(device) for k in batch if k.endswith("_bin") or k.endswith("_offset")}
            shape = batch_shape_input(batch, cfg.encoder)
            images = batch["image"].to(device)
            G = cfg.group_size
            with autocast_context(device, cfg.bf16):
                if shape is not None and (G > 1 or cfg.stage == "match"):
                    sf = model.encode_shape(shape[::G].to(device))  # a group's views are the same: once
                    sf = sf.repeat_interleave(G, 0) if G > 1 else sf
                    out = ({"match_logits": model.match_scores(images, sf)} if cfg.stage == "match"
                           else net(images, sf))
                else:
                    out = net(images, shape=None if shape is None else shape.to(device))
            aux = None
            if "match_logits" in out and (cfg.aux_match_weight > 0 or cfg.stage == "match"):
                tgt = view_targets(batch["angles_deg"].numpy(), mcfg.view_azimuths_deg, mcfg.view_elevations_deg,
                                   cfg.match_sigma_deg)
                logp = torch.log_softmax(out["match_logits"].float(), dim=1)
                aux = -(torch.as_tensor(tgt, device=device) * logp).sum(1).mean()
                aux_losses.append(float(aux.detach()))
            if cfg.stage == "match":
                loss = aux
            else:
                loss, parts = pose_loss(out, targets, cfg.huber_beta)
                if aux is not None:
                    loss = loss + cfg.aux_match_weight * aux
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lv = loss.detach()
            if ddp:
                torch.distributed.all_reduce(lv)
                lv /= world
            losses.append(float(lv))
            step += 1
            now = time.perf_counter()
            step_times.append(now - t_prev)
            cpu_times.append(time.process_time() - c_prev)
            t_prev, c_prev = now, time.process_time()
            if rank == 0 and (step % cfg.log_every == 0 or step == cfg.steps):
                win = losses[-cfg.log_every:]
                rec = {"step": step, "loss": float(np.mean(win)), "lr": cfg.lr_at(step - 1),
                       "realism": cfg.realism_at(step - 1), "samples_per_s": _rate(step_times, cfg.batch_size),
                       "time": time.time() - t_start}
                if aux_losses:
                    rec["aux_match_loss"] = float(np.mean(aux_losses[-cfg.log_every:]))
                append_jsonl(log_path, rec)
                live.update(step, rec, val)
            if cfg.val_every and step % cfg.val_every == 0 and step < cfg.steps and rank == 0:
                validate()
            if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
                save_ckpt()
                last_ckpt = time.time()
            over_time = cfg.time_budget_minutes > 0 and time.time() - t_start > cfg.time_budget_minutes * 60
            if ddp and cfg.time_budget_minutes > 0:  # all ranks must stop at the same step
                flag = torch.tensor([float(over_time)])
                torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                over_time = bool(flag.item())
            if (cfg.stop_at_step and step >= cfg.stop_at_step) or over_time:
                stopped_early = step < cfg.steps
                break
    save_ckpt()
    finished = step >= cfg.steps
    budget_spent = stopped_early and cfg.time_budget_minutes > 0 and not (cfg.stop_at_step and step >= cfg.stop_at_step)
    if rank == 0 and (finished or budget_spent):
        validate()
    weights = None
    summary = {"step": step, "finished": finished, "stopped_early": stopped_early,
               "final_loss": float(np.mean(losses[-cfg.log_every:])) if losses else None, "losses": losses,
               "samples_per_s": _rate(step_times, cfg.batch_size, warmup=0),
               "samples_per_s_steady": _rate(step_times, cfg.batch_size, warmup=2),
               "samples_per_cpu_s_steady": _rate(cpu_times, cfg.batch_size, warmup=2), "val": val,
               "world_size": world, "run_dir": str(run)}
    # A spent time budget exports too (resumable); a 'match' stage is an initialisation (its checkpoint), not weights.
    if rank == 0 and (finished or budget_spent) and cfg.export and cfg.stage == "pose":
        weights = str(export_run_weights(model, cfg, summary))
    summary["weights"] = weights
    if rank == 0:
        write_text_atomic(run / "metrics.json", json.dumps({k: v for k, v in summary.items() if k != "losses"}, indent=1))
    if ddp:
        torch.distributed.barrier()
    return summary


def _rate(step_times: list[float], batch: int, warmup: int = 2) -> float:
    t = step_times[warmup:] if len(step_times) > warmup else step_times
    return float(batch * len(t) / sum(t)) if t and sum(t) > 0 else 0.0


def export_run_weights(model, cfg: TrainConfig, summary: dict) -> Path:
    """Save the trained weights with provenance (data, command, seed, steps) under run_dir/weights."""
    from pfs_cli.weights import save_weights

    name = cfg.export_name or f"pfs-{cfg.encoder}-{Path(cfg.run_dir).name}"
    data = {"cache_dir": cfg.cache_dir, "extra_cache_dirs": cfg.extra_cache_dirs, "manifests": cfg.manifests,
            "train_splits": cfg.train_splits}
    prov = {"kind": "trained", "trainer": "pfs_cli.train", "data": data, "command": " ".join(sys.argv),
            "seed": cfg.seed, "steps": summary["step"], "batch_size": cfg.batch_size, "bf16": cfg.bf16,
            "world_size": summary["world_size"], "train_config": cfg.to_dict(),
            "date": time.strftime("%Y-%m-%d")}
    metrics = {"val_" + k: v for k, v in (summary.get("val") or {}).items()}
    metrics["final_train_loss"] = summary["final_loss"]
    return save_weights(model, Path(cfg.run_dir) / "weights" / f"{name}.pt", name, prov, metrics)

"""`pfs train` and `pfs train-comparator`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import app, boundary
from .options import stderr_console


@app.command("train", context_settings={"allow_extra_args": True, "ignore_unknown_options": False})
@boundary
def train_cmd(
    ctx: typer.Context,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="Training config (JSON or TOML; docs/TRAINING.md).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in the config's run_dir from its checkpoint.")] = False,
    encoder: Annotated[Optional[str], typer.Option(help="Override: mv, pc or none.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Override: optimisation steps.")] = None,
    run_dir: Annotated[Optional[str], typer.Option("--run-dir", help="Override: run folder (outside the repository).")] = None,
    cache_dir: Annotated[Optional[str], typer.Option("--cache-dir", help="Override: sample cache folder.")] = None,
    manifest: Annotated[Optional[list[str]], typer.Option("--manifest", help="Override: corpus manifest (repeatable).")] = None,
    fp32: Annotated[bool, typer.Option("--fp32", help="Train in fp32 instead of bf16 autocast.")] = False,
):
    """Train a model on mesh corpora (see docs/TRAINING.md). Extra KEY=VALUE arguments override config fields.

    Multi-process: torchrun --nproc_per_node N -m pfs_cli.train --config cfg.json
    """
    from ..train import TrainConfig, train

    overrides = list(ctx.args)
    for key, val in (("encoder", encoder), ("steps", steps), ("run_dir", run_dir), ("cache_dir", cache_dir)):
        if val is not None:
            overrides.append(f"{key}={val}")
    if manifest:
        overrides.append("manifests=" + json.dumps(list(manifest)))
    if fp32:
        overrides.append("bf16=false")
    cfg = TrainConfig.load(config, overrides)
    summary = train(cfg, resume=resume)
    stderr_console().print(f"step {summary['step']}, loss {summary['final_loss']}, val {summary.get('val')}, "
                     f"weights {summary.get('weights')}")


@app.command("train-comparator")
@boundary
def train_comparator_cmd(
    cache_dir: Annotated[Path, typer.Option("--cache-dir", help="Sample cache (`pfs data build-cache`).")],
    manifest: Annotated[list[Path], typer.Option("--manifest", help="The cache's corpus manifest (repeatable).")],
    run_dir: Annotated[Path, typer.Option("--run-dir", help="Run folder (outside the repository); resumes there.")],
    weights: Annotated[str, typer.Option(help="The pose network (id or .pt path) the comparator is for.")] = "pfs-mv-default",
    tuples: Annotated[int, typer.Option(help="Training tuples (training-split meshes).")] = 8000,
    val_tuples: Annotated[int, typer.Option("--val-tuples", help="Validation tuples, for the epoch choice.")] = 600,
    epochs: Annotated[int, typer.Option(help="Fine-tuning epochs.")] = 3,
    first_block: Annotated[int, typer.Option("--first-block", help="Copies of the match trunk's blocks from this one on are trained.")] = 12,
    seed: Annotated[int, typer.Option(help="Seed of the tuples and the fine-tuning.")] = 21,
    workers: Annotated[int, typer.Option(help="Render worker processes for the tuples (spawn; 0 = in this process).")] = 2,
    threads: Annotated[int, typer.Option(help="Torch threads for the fine-tuning.")] = 2,
):
    """Train the refinement's comparator for a network (docs/TRAINING.md) and write a weight set with it.

    The result, RUN_DIR/weights/<name>.pt with its manifest and <name>.comparator.pt, is used with
    `pfs predict --weights RUN_DIR/weights/<name>.pt`. Run it again with the same options to resume.
    """
    from ..train import ComparatorConfig, train_comparator

    cfg = ComparatorConfig(weights=weights, cache_dir=str(cache_dir), manifests=tuple(str(m) for m in manifest),
                           run_dir=str(run_dir), tuples=tuples, val_tuples=val_tuples, epochs=epochs,
                           first_block=first_block, seed=seed, workers=workers, threads=threads)
    console = stderr_console()
    res = train_comparator(cfg, log=lambda msg: console.print(msg, highlight=False, soft_wrap=True))
    v = res["validation_tuples"]
    console.print(f"comparator {res['comparator']} (epoch {res['best_epoch']}): validation truth > 10 deg "
                  f"{v['start']['gt>10']} -> {v['trained']['gt>10']}; weights {res['weights']}", highlight=False,
                  soft_wrap=True)

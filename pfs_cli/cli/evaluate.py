"""`pfs eval bop` and `pfs eval synthetic`: accuracy reports."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import boundary, eval_app
from .options import (
    Bf16Opt,
    JsonOpt,
    RefineOpt,
    RefineTranslationOpt,
    TtaOpt,
    TtaPassesOpt,
    WeightsOpt,
    make_predictor,
    num,
    pct,
    stderr_console,
    symmetry_option,
)


@eval_app.command("bop")
@boundary
def eval_bop_cmd(
    dataset: Annotated[Path, typer.Argument(metavar="DATASET_DIR", help="A BOP-format dataset folder (models/, test/...).")],
    split: Annotated[str, typer.Option(help="Split folder inside the dataset.")] = "test",
    objects: Annotated[Optional[str], typer.Option(help="Object ids, comma-separated (default: all with models).")] = None,
    min_visib: Annotated[float, typer.Option("--min-visib", help="Keep instances with visib_fract at least this.")] = 0.8,
    box: Annotated[str, typer.Option(help="Boxes: gt_visib (the paper's protocol), gt_obj, a JSON file of boxes, "
                                     "or detect (found from the mesh; adds box_recall_iou50 and median_box_iou).")] = "gt_visib",
    weights: WeightsOpt = None,
    baseline_weights: Annotated[Optional[str], typer.Option("--baseline-weights", help="Also evaluate these weights "
                                                            "(e.g. the shape-less Baseline) on the same instances.")] = None,
    random_shape: Annotated[bool, typer.Option("--random-shape/--no-random-shape", help="Also run with each instance given "
                                               "another object's mesh: what the 3D model adds.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Folder for report.json, report.md and the plots.")] = None,
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = None,
    refine: RefineOpt = True,
    refine_translation: RefineTranslationOpt = False,
    symmetry: Annotated[str, typer.Option("--symmetry", help="Symmetric objects: auto (the dataset's models_info.json "
                                          "symmetries where given, else the ones detected in the mesh), none (plain "
                                          "error, ADD), or a models_info-like JSON FILE {obj_id: {symmetries_continuous, "
                                          "symmetries_discrete}}.")] = "auto",
    as_json: JsonOpt = False,
):
    """Accuracy on a BOP-format dataset (real photos, ground-truth poses): Acc_pi/6, MedErr, ADD(-S)-0.1d."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from ..evaluate.bop import run_bop_eval
    from ..errors import PfsError

    obj_ids = None
    if objects:
        try:
            obj_ids = [int(v) for v in objects.split(",") if v.strip()]
        except ValueError:
            raise PfsError(f"--objects {objects!r}: expected comma-separated integers") from None
    if not 0.0 <= min_visib <= 1.0:
        raise PfsError(f"--min-visib {min_visib}: must be in [0, 1]")
    sym_mode = symmetry_option(symmetry, per_object=True)  # a bad FILE: one line, before the weights load
    if out is not None:
        from ..io import check_output_dir

        check_output_dir(out, "--out")
    predictor = make_predictor(weights, bf16, tta=tta, tta_passes=tta_passes, refine=refine,
                               refine_translation=refine_translation)
    extra = None
    if baseline_weights:
        extra = {"baseline": make_predictor(baseline_weights, bf16, tta=tta, tta_passes=tta_passes, refine=refine)}
    console = stderr_console()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True, disable=not sys.stderr.isatty()) as bar:
        tasks = {}

        def progress(stage, done, total):
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        summary = run_bop_eval(dataset, predictor, split=split, objects=obj_ids, min_visib=min_visib, box=box,
                               out_dir=out, random_shape=random_shape, extra_predictors=extra, progress=progress,
                               symmetry=symmetry if isinstance(sym_mode, dict) else sym_mode)
    if as_json:
        print(json.dumps(summary))
    else:
        console.print(f"{summary['n_instances']} instances: Acc_pi/6 {pct(summary['acc_pi6'])}, "
                      f"MedErr {num(summary['median_err_deg'])} deg, ADD(-S)-0.1d {pct(summary['add_01d'])}"
                      + (f"; box recall@0.5 {pct(summary['box_recall_iou50'])}, median box IoU "
                         f"{summary['median_box_iou']:.2f}" if summary.get("box_recall_iou50") is not None else "")
                      + (f"; report in {out}/" if out else ""))


@eval_app.command("synthetic")
@boundary
def eval_synthetic_cmd(
    testset: Annotated[Path, typer.Argument(metavar="TESTSET_DIR", help="Made by `pfs data build-testset`.")],
    weights: WeightsOpt = None,
    random_shape: Annotated[bool, typer.Option("--random-shape", help="Give each sample another mesh's shape.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Folder for report.json and report.md.")] = None,
    limit: Annotated[Optional[int], typer.Option(help="Only the first N samples.")] = None,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = None,
    refine: RefineOpt = True,
    bf16: Bf16Opt = False,
    symmetry: Annotated[str, typer.Option("--symmetry", help="Symmetric meshes: auto (each mesh's symmetry detected), "
                                          "none (plain error, as the recorded synthetic rows before session 23), or "
                                          "a JSON FILE {mesh_id: {symmetries_continuous, symmetries_discrete}}: the "
                                          "predictions and the error use it.")] = "auto",
    as_json: JsonOpt = False,
):
    """Acc_pi/6 and MedErr on a synthetic test set of held-out meshes, per category and mean."""
    from ..evaluate.synthetic import evaluate_synthetic
    from ..tta import predictor_tta
    from ..weights import DEFAULT_WEIGHTS_NAME

    tta_arg = predictor_tta(tta, tta_passes)  # a bad count: one line, before the work
    sym_mode = symmetry_option(symmetry, per_object=True, key=str)  # a bad FILE: one line, before the weights load
    if out is not None:
        from ..io import check_output_dir

        check_output_dir(out, "--out")
    rep = evaluate_synthetic(weights or DEFAULT_WEIGHTS_NAME, testset, out_dir=out, bf16=bf16, limit=limit,
                             random_shape=random_shape, tta=tta_arg, refine=refine, symmetry=sym_mode)
    if as_json:
        print(json.dumps(rep))
    else:
        o, m = rep["overall"], rep["mean_over_categories"]
        stderr_console().print(f"{o['n']} samples: Acc_pi/6 {o['acc_pi6']:.1f}%, MedErr {o['median_err_deg']:.1f} deg "
                         f"(mean over categories {m['acc_pi6']:.1f}% / {m['median_err_deg']:.1f} deg)")

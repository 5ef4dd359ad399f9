"""Evaluation (re-exports only): metrics, the runner that scores any predictor, the synthetic test set,
the BOP benchmark and the reports.

metrics (pure pose metrics), runner (a predictor on (image, box, truth) samples, scored one by one),
synthetic (the fixed synthetic test set of novel meshes: build and evaluate), bop_format (reading and
validating BOP datasets), bop_boxes (box files and their assignment to instances), bop (the BOP
harness :func:`run_bop_eval`), report (report.json, report.md, plots, contact sheet).
"""

from .bop import run_bop_eval
from .bop_boxes import assign_file_boxes, read_box_file
from .bop_format import (BopDataset, BopError, BopInstance, BopObject, load_bop_dataset, load_model_points,
                         read_models_info, read_scene)
from .metrics import (ACC_THRESHOLD_DEG, ADD_DIAMETER_FRACTION, Symmetry, acc_pi6, accuracy_curve_pct,
                      accuracy_pct, add_accuracy_pct, add_error, adds_error, closest_point_distances,
                      mean_over_groups, median_error, rotation_error_deg, summarize, symmetric_rotation_error_deg,
                      symmetry_from_4x4, translation_error)
from .report import bop_report_doc, jsonable, markdown_report, write_figures, write_report
from .runner import EvalPredictor, Method, RunResult, Sample, predict_batch, run
from .synthetic import SyntheticTestsetError, build_synthetic_testset, evaluate_synthetic, synthetic_report_markdown

__all__ = [
    "ACC_THRESHOLD_DEG",
    "ADD_DIAMETER_FRACTION",
    "BopDataset",
    "BopError",
    "BopInstance",
    "BopObject",
    "EvalPredictor",
    "Method",
    "RunResult",
    "Sample",
    "Symmetry",
    "SyntheticTestsetError",
    "acc_pi6",
    "accuracy_curve_pct",
    "accuracy_pct",
    "add_accuracy_pct",
    "add_error",
    "adds_error",
    "assign_file_boxes",
    "bop_report_doc",
    "build_synthetic_testset",
    "closest_point_distances",
    "evaluate_synthetic",
    "jsonable",
    "load_bop_dataset",
    "load_model_points",
    "markdown_report",
    "mean_over_groups",
    "median_error",
    "predict_batch",
    "read_box_file",
    "read_models_info",
    "read_scene",
    "rotation_error_deg",
    "run",
    "run_bop_eval",
    "summarize",
    "symmetric_rotation_error_deg",
    "symmetry_from_4x4",
    "synthetic_report_markdown",
    "translation_error",
    "write_figures",
    "write_report",
]

"""Training: the pose network (config, data stream, loop, initialisation, export) and the refinement's comparator.

Modules: :mod:`~pfs_cli.train.config` (TrainConfig), :mod:`~pfs_cli.train.stream` (datasets and the keys of
each step), :mod:`~pfs_cli.train.validation`, :mod:`~pfs_cli.train.init` (initialisation, growing the views),
:mod:`~pfs_cli.train.loop` (``train``, the run folder, export), :mod:`~pfs_cli.train.live` (the terminal
display), :mod:`~pfs_cli.train.comparator` and :mod:`~pfs_cli.train.comparator_tune` (``pfs train-comparator``).
``python -m pfs_cli.train --config cfg.json`` (:mod:`~pfs_cli.train.__main__`) is the torchrun entry.
"""

from .comparator import ComparatorConfig, ComparatorTrainError
from .comparator_tune import train_comparator
from .config import TrainConfig, TrainError
from .init import init_imagenet, init_model_from
from .loop import export_run_weights, train
from .stream import make_datasets
from .validation import evaluate_batches

__all__ = [
    "ComparatorConfig",
    "ComparatorTrainError",
    "TrainConfig",
    "TrainError",
    "evaluate_batches",
    "export_run_weights",
    "init_imagenet",
    "init_model_from",
    "make_datasets",
    "train",
    "train_comparator",
]

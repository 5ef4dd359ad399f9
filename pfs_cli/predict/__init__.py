"""Prediction: photos + a shape -> pose records (re-exports only).

predictor (batches of crops -> :class:`PoseEstimate`), refine (render-and-compare), record (the
``pfs-pose/1`` JSON, boxes files), estimator (:class:`PoseEstimator`, the public Python API). The
placement of a rotation in a box is :func:`pfs_cli.camera.place_in_box` (overlay.py needs it too).
"""

from .estimator import ImageInput, PoseEstimator, Shape, choose_box, prepare_image
from .predictor import PoseEstimate, Predictor
from .record import RECORD_SCHEMA, BoxesError, pose_record, read_boxes_file
from .refine import RefineConfig, Refiner, can_refine

__all__ = [
    "RECORD_SCHEMA",
    "BoxesError",
    "ImageInput",
    "PoseEstimate",
    "PoseEstimator",
    "Predictor",
    "RefineConfig",
    "Refiner",
    "Shape",
    "can_refine",
    "choose_box",
    "pose_record",
    "prepare_image",
    "read_boxes_file",
]

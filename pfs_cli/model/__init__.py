"""The Pose from Shape network (re-exports only)."""

from .decode import (
    DecodedViewpoints,
    blender_view_to_pfs_deg,
    decode_viewpoints,
    pose_loss,
    starmap_to_pfs_deg,
    targets_from_angles,
)
from .efficientnet import fold_batch_norms
from .encoders import ImageEncoder, MultiViewEncoder, PointNetEncoder
from .posenet import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PAPER_VIEW_AZIMUTHS_DEG,
    PAPER_VIEW_ELEVATIONS_DEG,
    ModelConfig,
    PoseNet,
    autocast_context,
    normalise_images,
)
from .resnet import ResNet18

__all__ = [
    "DecodedViewpoints",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ImageEncoder",
    "ModelConfig",
    "MultiViewEncoder",
    "PAPER_VIEW_AZIMUTHS_DEG",
    "PAPER_VIEW_ELEVATIONS_DEG",
    "PointNetEncoder",
    "PoseNet",
    "ResNet18",
    "autocast_context",
    "blender_view_to_pfs_deg",
    "decode_viewpoints",
    "fold_batch_norms",
    "normalise_images",
    "pose_loss",
    "starmap_to_pfs_deg",
    "targets_from_angles",
]

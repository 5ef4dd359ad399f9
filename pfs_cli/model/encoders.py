"""Image and shape encoders of Pose from Shape.

Inputs here are already normalised (see :func:`pfs_cli.model.posenet.normalise_images`);
the encoders are plain networks. Parameter names mirror the original
PoseFromShape checkpoints (docs/WEIGHTS.md, "Converting the authors' checkpoints"):

* :class:`ImageEncoder` is itself a ResNet-18 (keys ``img_encoder.conv1...``,
  ``img_encoder.fc``), fc ``8 * width -> img_feature_dim`` (1024 in the paper).
* :class:`MultiViewEncoder` holds ONE ResNet-18 ``render_encoder`` shared by all
  views (keys ``shape_encoder.render_encoder.*``), fc ``8 * width -> F``; the
  per-view features are concatenated in view order: ``[view0 | view1 | ...]``.
* :class:`PointNetEncoder` is PointNet's shared MLP 3-64-128-1024 with BN, ReLU
  except after the last layer, then a max-pool over points (keys
  ``shape_encoder.conv1..3``, ``bn1..3``).

The shape-less Baseline ("none") has no shape encoder at all.

Glossary of matching (the words the code and docs use for one thing each):

* **match encoder** (:class:`SpatialMatchEncoder`, ``PoseNet.match_encoder``): the spatial
  encoder shared by the query crop and the views; older text calls it the *matcher* or the
  *match trunk*. ``fusion='match'`` feeds its query-view cosine similarities (the model output
  ``match_logits``) to the head.
* **comparator** (:class:`MatchComparator`): a copy of the match encoder's top blocks fine-tuned
  to rank renders a few degrees apart; only the refinement's polish uses it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .resnet import ResNet18


class ImageEncoder(ResNet18):
    """Query crops [B, 3, H, W] -> image features [B, img_feature_dim]."""

    def __init__(self, img_feature_dim: int = 1024, base_width: int = 64):
        super().__init__(out_dim=img_feature_dim, base_width=base_width)
        self.img_feature_dim = int(img_feature_dim)


class MultiViewEncoder(nn.Module):
    """Rendered views [B, V, 3, S, S] -> shape features [B, V * F] (one shared ResNet-18)."""

    def __init__(self, n_views: int = 12, view_feature_dim: int = 256, base_width: int = 64):
        super().__init__()
        self.n_views = int(n_views)
        self.view_feature_dim = int(view_feature_dim)
        self.render_encoder = ResNet18(out_dim=view_feature_dim, base_width=base_width)

    @property
    def out_dim(self) -> int:
        return self.n_views * self.view_feature_dim

    def encode_views(self, views: Tensor) -> Tensor:
        """[B, V, 3, S, S] -> per-view features [B, V, F]."""
        if views.dim() != 5 or views.shape[1] != self.n_views or views.shape[2] != 3:
            raise ValueError(f"views must be [B, {self.n_views}, 3, S, S], got {list(views.shape)}")
        b, v = views.shape[:2]
        feats = self.render_encoder(views.reshape(b * v, *views.shape[2:]))
        return feats.reshape(b, v, self.view_feature_dim)

    def forward(self, views: Tensor) -> Tensor:
        """[B, V, 3, S, S] -> [B, V * F], views concatenated in order (as the original)."""
        return self.encode_views(views).flatten(1)


class PointNetEncoder(nn.Module):
    """Surface points [B, 3, N] -> shape features [B, 1024] (PointNet, max-pooled)."""

    out_dim = 1024

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv1d(3, 64, 1)
        self.conv2 = nn.Conv1d(64, 128, 1)
        self.conv3 = nn.Conv1d(128, 1024, 1)
        self.bn1 = nn.BatchNorm1d(64)
        self.bn2 = nn.BatchNorm1d(128)
        self.bn3 = nn.BatchNorm1d(1024)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, points: Tensor) -> Tensor:
        """[B, 3, N] -> [B, 1024]."""
        if points.dim() != 3 or points.shape[1] != 3:
            raise ValueError(f"points must be [B, 3, N], got {list(points.shape)}")
        x = self.relu(self.bn1(self.conv1(points)))
        x = self.relu(self.bn2(self.conv2(x)))
        x = self.bn3(self.conv3(x))  # no ReLU after the last layer
        return torch.amax(x, dim=2)


# EfficientNet-Lite0 blocks kept by the spatial matcher: through stage 6 (192 channels, stride 32).
MATCH_TRUNK_BLOCKS = 15


class SpatialMatchEncoder(nn.Module):
    """Images [N, 3, H, W] in [0, 1] -> spatial match features [N, C * grid * grid].

    Fusion 'match' with ``match_encoder: effnet_lite0``: an EfficientNet-Lite0 trunk (ImageNet
    initialised in training, through stage 6) on the grey-scale image resized to ``size_px``, its
    feature map average-pooled to ``grid x grid`` cells and flattened. Unlike a globally pooled
    feature, the cells keep where parts of the object are, which is what tells viewpoints apart
    (benchmarks/trials.md, run 7). Query and views both go through it; their cosine is the match.
    """

    def __init__(self, size_px: int = 112, grid: int = 4):
        super().__init__()
        from .efficientnet import EfficientNetLite0

        self.size_px, self.grid = int(size_px), int(grid)
        self.net = EfficientNetLite0(n_blocks=MATCH_TRUNK_BLOCKS)
        # Learnable temperature of the match cosines (log scale).
        self.log_scale = nn.Parameter(torch.tensor(3.0))

    @property
    def out_dim(self) -> int:
        return self.net.map_channels * self.grid * self.grid

    def grey_input(self, images: Tensor) -> Tensor:
        """Images [N, 3, H, W] in [0, 1] -> grey [N, 1, size_px, size_px] in [0, 1] (before normalising)."""
        grey = (images * images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(-3, keepdim=True)
        return F.interpolate(grey, size=(self.size_px, self.size_px), mode="bilinear", align_corners=False,
                             antialias=True)

    @staticmethod
    def trunk_input_from_grey(grey: Tensor) -> Tensor:
        """Grey [N, 1, S, S] in [0, 1] -> the trunk's normalised 3-channel input."""
        from .efficientnet import signed_norm

        return signed_norm(grey).expand(-1, 3, -1, -1)

    def trunk_input(self, images: Tensor) -> Tensor:
        """Images [N, 3, H, W] in [0, 1] -> the trunk's input: grey, resized to ``size_px``, normalised."""
        return self.trunk_input_from_grey(self.grey_input(images))

    def forward(self, images: Tensor) -> Tensor:
        fmap = self.net.forward_map(self.trunk_input(images))
        return F.adaptive_avg_pool2d(fmap, self.grid).flatten(1)


class MatchComparator(nn.Module):
    """The refinement's comparator: the match trunk with its blocks from ``first_block`` on replaced by
    copies fine-tuned to score renders near the true rotation above renders farther from it.

    The pose network's match features were trained to pick the nearest of 24 views, 30-60 deg apart;
    the refinement's search compares renders a few degrees apart, where they are noisy (benchmarks/trials.md,
    session 10: the truth scored lower than the found rotation in 98% of hits). Only the copies are stored
    (its own small weight file, named in the network's manifest); the blocks before ``first_block`` are the
    network's own, shared and frozen. :meth:`forward` gives unit features like ``SpatialMatchEncoder``'s.
    """

    def __init__(self, first_block: int = 11):
        super().__init__()
        from .efficientnet import EfficientNetLite0

        if not 1 <= first_block < MATCH_TRUNK_BLOCKS:
            raise ValueError(f"first_block must be in 1..{MATCH_TRUNK_BLOCKS - 1}, got {first_block}")
        self.first_block = int(first_block)
        self.top = nn.Sequential(*list(EfficientNetLite0(n_blocks=MATCH_TRUNK_BLOCKS).blocks)[first_block:])

    @classmethod
    def from_match_encoder(cls, encoder: SpatialMatchEncoder, first_block: int = 11) -> MatchComparator:
        """A comparator that starts as the encoder itself (copies of its blocks), for fine-tuning; of an encoder
        whose batch norms are folded (:func:`pfs_cli.model.fold_batch_norms`: the fast inference path) the copies
        are folded too."""
        import copy

        m = cls(first_block)
        m.top = copy.deepcopy(nn.Sequential(*list(encoder.net.blocks)[first_block:]))
        m.top.requires_grad_(True)  # trainable like new blocks, even when the encoder is frozen
        return m

    def bottom(self, encoder: SpatialMatchEncoder, trunk_input: Tensor) -> Tensor:
        """The shared, frozen part: the encoder's stem and blocks before ``first_block``."""
        return encoder.net.forward_map(trunk_input, n_blocks=self.first_block)

    def head(self, encoder: SpatialMatchEncoder, bottom_map: Tensor) -> Tensor:
        """The fine-tuned blocks, pooled to the encoder's grid -> unit features [N, C * grid * grid]."""
        fmap = self.top(bottom_map)
        return F.normalize(F.adaptive_avg_pool2d(fmap, encoder.grid).flatten(1).float(), dim=1)

    def forward(self, encoder: SpatialMatchEncoder, images: Tensor) -> Tensor:
        return self.head(encoder, self.bottom(encoder, encoder.trunk_input(images)))

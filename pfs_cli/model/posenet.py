"""The Pose from Shape network: configuration and model.

``PoseNet(config)`` takes query crops and a shape (rendered views or a point
cloud) and returns, for each angle of :data:`pfs_cli.pose.ANGLE_NAMES`, bin
logits and raw (pre-tanh) bin offsets. :mod:`pfs_cli.model.decode` turns them
into viewpoints.

Input contract (the model normalises inside, following its config):

* ``images``: query crops, float RGB in [0, 1], [B, 3, H, W], resize-padded to
  ``config.image_size_px`` (any size runs; that one matches training).
* ``views`` (encoder 'mv'): renders in [0, 1], [B, V, 3, S, S], V =
  ``config.n_views`` in the order of ``config.view_azimuths_deg`` /
  ``config.view_elevations_deg``, S = ``config.view_size_px``.
* ``points`` (encoder 'pc'): [B, 3, N] surface points of the normalised mesh
  (unit bounding sphere), N = ``config.n_points`` in training.

Submodule names mirror the original checkpoints: ``img_encoder``,
``shape_encoder`` (``shape_encoder.render_encoder`` for 'mv'), ``compress``
(Linear, BN1d, ReLU x 3 at indices 0..8) and the heads ``fc_cls_azi/ele/inp``,
``fc_reg_azi/ele/inp``. The fused vector is ``cat(shape_feature,
image_feature)``: shape FIRST, as in the original.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pfs_cli.pose import ANGLE_NAMES, ANGLE_RANGES, BIN_SIZE_DEG, n_bins

from .encoders import MATCH_TRUNK_BLOCKS, ImageEncoder, MultiViewEncoder, PointNetEncoder, SpatialMatchEncoder

ENCODER_KINDS = ("mv", "pc", "none")
FUSION_KINDS = ("concat", "match")
MATCH_ENCODERS = ("views", "effnet_lite0")
NORMALISATIONS = ("none", "imagenet")
ANGLE_CONVENTIONS = ("pfs-v1", "starmap")
VIEW_STYLES = ("pfs", "blender-original")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# The paper's 12 views: elevation 0 at azimuths 0, 60, ..., 300, then elevation 30.
PAPER_VIEW_AZIMUTHS_DEG = tuple(float(a) for a in range(0, 360, 60)) * 2
PAPER_VIEW_ELEVATIONS_DEG = (0.0,) * 6 + (30.0,) * 6

# Head name suffixes of the original checkpoints, per pose angle.
HEAD_SUFFIX = {"azimuth": "azi", "elevation": "ele", "inplane": "inp"}


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and input conventions of a PoseNet. Defaults = the CPU default."""

    # Shape encoder: 'mv' (12 rendered views, the paper's best), 'pc' (PointNet), 'none' (Baseline).
    encoder: str = "mv"
    # Fusion of shape and image features: 'concat' (the paper) or 'match' (concat plus the V
    # cosine similarities between the query and each view, both through the view encoder; 'mv' only).
    fusion: str = "concat"
    # Fusion 'match' only: also add a linear map of the V similarities straight to the azimuth and
    # elevation logits (``match_to_azi`` / ``match_to_ele``), initialised so that a view votes for the
    # bins near its own camera angle (a Gaussian of match_skip_sigma_deg); the MLP refines on top.
    match_skip: bool = False
    match_skip_sigma_deg: float = 30.0
    # Fusion 'match' only: where the similarities come from. 'views': the view encoder's pooled
    # features; 'effnet_lite0': a separate EfficientNet-Lite0 trunk (``match_encoder``, ImageNet
    # initialised in training) comparing grey feature maps on a match_grid x match_grid grid, at
    # match_size_px (pfs_cli.model.encoders.SpatialMatchEncoder). Its view features are part of the
    # shape feature, after the V * F concatenation part.
    match_encoder: str = "views"
    match_size_px: int = 112
    match_grid: int = 4
    # ResNet-18 base width of the image and view encoders (64 = paper, 32 = CPU default).
    resnet_width: int = 32
    # Side of the square query crop, pixels (224 in the paper).
    image_size_px: int = 128
    # Framing of the query crop around a box (pfs_cli.camera.network_crop_box). 0: the box itself,
    # resize-and-pad with zero padding (the paper; converted checkpoints). s > 0: the square box of
    # side s x the box's longer side, same centre, so the crop holds context around the object as
    # pfs training composes it (AugmentConfig.box_scale, whose mean is 1.125).
    crop_context: float = 0.0
    # Side of each square rendered view, pixels (224 in the paper).
    view_size_px: int = 64
    # Per-view camera azimuths, degrees, pfs-v1 convention (pfs_cli.pose), in input order.
    view_azimuths_deg: tuple[float, ...] = PAPER_VIEW_AZIMUTHS_DEG
    # Per-view camera elevations, degrees, same order and length as view_azimuths_deg.
    view_elevations_deg: tuple[float, ...] = PAPER_VIEW_ELEVATIONS_DEG
    # The view style the weights were trained on: 'pfs' (pfs_cli.render's grey views) or 'blender-original'
    # (converted original checkpoints: the authors' Blender 2.77 renders). A label only, recorded in the
    # manifest and in embeddings (which must match it): every model's views are rendered by pfs_cli.render
    # in its grey style; nothing imitates Blender's (docs/WEIGHTS.md, "Not matched: the renders").
    view_style: str = "pfs"
    # Feature size F per view ('mv'); the shape feature is V * F (256 in the paper).
    view_feature_dim: int = 256
    # Image feature size (1024 in the paper).
    img_feature_dim: int = 1024
    # Output sizes of the three Linear+BN+ReLU fusion layers (800, 400, 200 in the paper).
    fusion_dims: tuple[int, ...] = (800, 400, 200)
    # Angle bin size, degrees (15: 24 azimuth, 12 elevation, 24 in-plane bins).
    bin_size_deg: float = BIN_SIZE_DEG
    # Points sampled on the surface for 'pc' (2500 in the paper).
    n_points: int = 2500
    # Normalisation of the views after [0, 1]: 'none' (the original) or 'imagenet'.
    view_norm: str = "none"
    # Normalisation of the query after [0, 1]: 'imagenet' (mean/std below) or 'none'.
    query_norm: str = "imagenet"
    # Meaning of the decoded angles: 'pfs-v1' (native) or 'starmap' (converted original
    # checkpoints; mapped by pfs_cli.model.decode.starmap_to_pfs_deg).
    angle_convention: str = "pfs-v1"

    def __post_init__(self):
        object.__setattr__(self, "view_azimuths_deg", tuple(float(a) for a in self.view_azimuths_deg))
        object.__setattr__(self, "view_elevations_deg", tuple(float(e) for e in self.view_elevations_deg))
        object.__setattr__(self, "fusion_dims", tuple(int(d) for d in self.fusion_dims))
        object.__setattr__(self, "bin_size_deg", float(self.bin_size_deg))
        self._check_choice("encoder", ENCODER_KINDS)
        self._check_choice("fusion", FUSION_KINDS)
        self._check_choice("match_encoder", MATCH_ENCODERS)
        self._check_choice("view_norm", NORMALISATIONS)
        self._check_choice("query_norm", NORMALISATIONS)
        self._check_choice("angle_convention", ANGLE_CONVENTIONS)
        self._check_choice("view_style", VIEW_STYLES)
        if len(self.view_azimuths_deg) != len(self.view_elevations_deg) or not self.view_azimuths_deg:
            raise ValueError("view_azimuths_deg and view_elevations_deg must be non-empty and of equal length")
        positive = ("resnet_width", "image_size_px", "view_size_px", "view_feature_dim", "img_feature_dim", "n_points")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"model config {name} must be positive, got {getattr(self, name)}")
        if not self.fusion_dims or min(self.fusion_dims) < 1:
            raise ValueError(f"model config fusion_dims must be positive sizes, got {self.fusion_dims}")
        if not 0.0 < self.bin_size_deg <= 180.0:
            raise ValueError(f"model config bin_size_deg must be in (0, 180], got {self.bin_size_deg}")
        for angle in ANGLE_NAMES:
            if abs(n_bins(angle, self.bin_size_deg) * self.bin_size_deg - ANGLE_RANGES[angle][1]) > 1e-6:
                raise ValueError(f"bin_size_deg {self.bin_size_deg} does not divide the {angle} range")
        if self.fusion == "match" and self.encoder != "mv":
            raise ValueError("fusion 'match' needs encoder 'mv'")
        if self.match_skip and self.fusion != "match":
            raise ValueError("match_skip needs fusion 'match'")
        if self.match_encoder != "views" and self.fusion != "match":
            raise ValueError(f"match_encoder {self.match_encoder!r} needs fusion 'match'")
        if self.match_size_px < 32 or self.match_grid < 1:
            raise ValueError(f"match_size_px must be >= 32 and match_grid >= 1, got {self.match_size_px}, "
                             f"{self.match_grid}")
        if not (self.crop_context == 0.0 or 0.5 <= self.crop_context <= 3.0):
            raise ValueError(f"model config crop_context must be 0 or in [0.5, 3], got {self.crop_context}")
        if not self.match_skip_sigma_deg > 0:
            raise ValueError(f"match_skip_sigma_deg must be positive, got {self.match_skip_sigma_deg}")

    def _check_choice(self, name: str, choices: tuple[str, ...]) -> None:
        if getattr(self, name) not in choices:
            raise ValueError(f"model config {name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The paper's architecture (width 64, 224 px query and views)."""
        return cls(**{"resnet_width": 64, "image_size_px": 224, "view_size_px": 224, **overrides})

    @classmethod
    def cpu_default(cls, **overrides) -> "ModelConfig":
        """The pfs CPU default (width 32, 128 px query, 64 px views)."""
        return cls(**overrides)

    @property
    def n_views(self) -> int:
        return len(self.view_azimuths_deg)

    @property
    def concat_shape_dim(self) -> int:
        """Size of the shape feature part fed to ``compress``: V * F ('mv'), 1024 ('pc'), 0 ('none')."""
        return {"mv": self.n_views * self.view_feature_dim, "pc": PointNetEncoder.out_dim, "none": 0}[self.encoder]

    @property
    def match_feature_dim(self) -> int:
        """Per-view size of the spatial match feature (match_encoder 'effnet_lite0'), else 0."""
        if self.match_encoder != "effnet_lite0":
            return 0
        from .efficientnet import LITE0_STAGES

        channels = [c for _, _, _, c, r in LITE0_STAGES for _ in range(r)][MATCH_TRUNK_BLOCKS - 1]
        return channels * self.match_grid ** 2

    @property
    def shape_feature_dim(self) -> int:
        """Size of the (cacheable) shape feature: the concat part, then V x the match feature."""
        return self.concat_shape_dim + self.n_views * self.match_feature_dim

    @property
    def fused_dim(self) -> int:
        """Input size of ``compress.0``."""
        extra = self.n_views if self.fusion == "match" else 0
        return self.concat_shape_dim + self.img_feature_dim + extra

    def n_bins(self, angle: str) -> int:
        return n_bins(angle, self.bin_size_deg)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`. Unknown fields are an error; missing ones take defaults."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config field(s) {', '.join(unknown)} (made by a newer pfs?)")
        return cls(**d)


def match_skip_kernel(config: ModelConfig, angle: str) -> Tensor:
    """Initial ``match_to_*`` weights [n_bins, V]: Gaussian in the angle between bin centre and view.

    Azimuth: circular distance between the bin centre and each view's azimuth; elevation: between
    the bin centre and each view's elevation. Divided by the similarity scale at initialisation
    (10), so a perfect match (cosine 1 vs 0) adds about +1 logit to the bins around its view.
    """
    lo = ANGLE_RANGES[angle][0]
    size = config.bin_size_deg
    centres = torch.tensor([lo + (b + 0.5) * size for b in range(config.n_bins(angle))], dtype=torch.float64)
    view = torch.tensor(config.view_azimuths_deg if angle == "azimuth" else config.view_elevations_deg,
                        dtype=torch.float64)
    d = centres[:, None] - view[None, :]
    if angle == "azimuth":
        d = (d + 180.0) % 360.0 - 180.0
    k = torch.exp(-0.5 * (d / config.match_skip_sigma_deg) ** 2)
    return (k / 10.0).to(torch.float32)


def normalise_images(images: Tensor, kind: str) -> Tensor:
    """Normalise [..., 3, H, W] images in [0, 1]: 'none' (identity) or 'imagenet' (mean/std)."""
    if kind == "none":
        return images
    if kind != "imagenet":
        raise ValueError(f"unknown normalisation {kind!r}")
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(3, 1, 1)
    return (images - mean) / std


def autocast_context(device: torch.device | str, enabled: bool):
    """bf16 autocast on ``device`` when ``enabled`` (a real bool: torch 2.13 rejects ints)."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=True)


class PoseNet(nn.Module):
    """Pose from Shape: query crops + shape -> per-angle bin logits and offsets.

    Outputs (:meth:`forward`): ``{f"{angle}_logits": [B, n_bins], f"{angle}_offsets":
    [B, n_bins]}`` for angle in ``ANGLE_NAMES``; offsets are raw (apply tanh).
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        self.img_encoder = ImageEncoder(config.img_feature_dim, config.resnet_width)
        self.shape_encoder: nn.Module | None
        if config.encoder == "mv":
            self.shape_encoder = MultiViewEncoder(config.n_views, config.view_feature_dim, config.resnet_width)
        elif config.encoder == "pc":
            self.shape_encoder = PointNetEncoder()
        else:
            self.shape_encoder = None
        layers: list[nn.Module] = []
        d_in = config.fused_dim
        for d_out in config.fusion_dims:
            layers += [nn.Linear(d_in, d_out), nn.BatchNorm1d(d_out), nn.ReLU(inplace=True)]
            d_in = d_out
        self.compress = nn.Sequential(*layers)
        for angle in ANGLE_NAMES:
            suffix = HEAD_SUFFIX[angle]
            setattr(self, f"fc_cls_{suffix}", nn.Linear(d_in, config.n_bins(angle)))
            setattr(self, f"fc_reg_{suffix}", nn.Linear(d_in, config.n_bins(angle)))
        if config.fusion == "match":
            # Learnable temperature of the cosine similarities (log scale, starts at 10).
            self.match_log_scale = nn.Parameter(torch.tensor(math.log(10.0)))
        if config.match_encoder == "effnet_lite0":
            self.match_encoder = SpatialMatchEncoder(config.match_size_px, config.match_grid)
        if config.match_skip:
            for angle in ("azimuth", "elevation"):
                lin = nn.Linear(config.n_views, config.n_bins(angle))
                with torch.no_grad():
                    lin.weight.copy_(match_skip_kernel(config, angle))
                    lin.bias.zero_()
                setattr(self, f"match_to_{HEAD_SUFFIX[angle]}", lin)

    # -- encoders ---------------------------------------------------------------------------

    def encode_image(self, images: Tensor) -> Tensor:
        """Query crops [B, 3, H, W] in [0, 1] -> image features [B, img_feature_dim]."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got {list(images.shape)}")
        return self.img_encoder(normalise_images(images, self.config.query_norm))

    def encode_shape(self, shape: Tensor | None) -> Tensor | None:
        """Shape -> shape feature [B, shape_feature_dim]; ``None`` for encoder 'none'.

        'mv': views [B, V, 3, S, S] in [0, 1]; 'pc': points [B, 3, N].
        The result can be cached and passed to :meth:`forward` for any batch of images.
        """
        kind = self.config.encoder
        if kind == "none":
            return None
        if shape is None:
            raise ValueError(f"encoder {kind!r} needs a shape input ({'views' if kind == 'mv' else 'points'})")
        if kind == "mv":
            feature = self.shape_encoder(normalise_images(shape, self.config.view_norm))
            if self.config.match_encoder == "effnet_lite0":
                match = self.match_encoder(shape.flatten(0, 1)).reshape(shape.shape[0], -1)
                feature = torch.cat([feature, match.to(feature.dtype)], dim=1)
            return feature
        return self.shape_encoder(shape)

    # -- forward ----------------------------------------------------------------------------

    def forward(
        self, images: Tensor, shape_feature: Tensor | None = None, *, shape: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Images [B, 3, H, W] in [0, 1] + shape feature -> head outputs.

        ``shape_feature``: [B, D], or [1, D] / [D] broadcast to the batch (a cached
        embedding). Alternatively pass the raw ``shape=`` (views or points) and it is
        encoded here (one call, e.g. for DDP training). Ignored for encoder 'none'.
        """
        if shape is not None:
            shape_feature = self.encode_shape(shape)
        return self.forward_encoded(self.encode_query(images), shape_feature)

    def encode_query(self, images: Tensor) -> dict[str, Tensor | None]:
        """The image side of :meth:`forward`, computed once per image batch: ``{"image": [B, img_feature_dim],
        "match": the query's match feature or None}`` (test-time augmentation reuses it for every shape)."""
        match = None
        if self.config.encoder != "none" and self.config.fusion == "match":
            match = self._match_query_feature(images)
        return {"image": self.encode_image(images), "match": match}

    def forward_encoded(self, query: dict[str, Tensor | None], shape_feature: Tensor | None) -> dict[str, Tensor]:
        """Head outputs from :meth:`encode_query`'s result and a shape feature (see :meth:`forward`)."""
        image_feature = query["image"]
        parts = [image_feature]
        if self.config.encoder != "none":
            shape_feature = self._broadcast_shape_feature(shape_feature, image_feature.shape[0])
            parts.insert(0, shape_feature[:, : self.config.concat_shape_dim])  # shape FIRST, as in the original
            if self.config.fusion == "match":
                match_logits = self._match_logits(query["match"], shape_feature)
                parts.append(match_logits)
        x = self.compress(torch.cat([p.to(image_feature.dtype) for p in parts], dim=1))
        out: dict[str, Tensor] = {}
        for angle in ANGLE_NAMES:
            suffix = HEAD_SUFFIX[angle]
            out[f"{angle}_logits"] = getattr(self, f"fc_cls_{suffix}")(x)
            out[f"{angle}_offsets"] = getattr(self, f"fc_reg_{suffix}")(x)
            if self.config.match_skip and angle != "inplane":
                skip = getattr(self, f"match_to_{suffix}")(match_logits.to(x.dtype))
                out[f"{angle}_logits"] = out[f"{angle}_logits"] + skip
        if self.config.encoder != "none" and self.config.fusion == "match":
            out["match_logits"] = match_logits  # [B, V]: for the auxiliary nearest-view loss in training
        return out

    def forward_tta(self, images: Tensor, shape_features: list, transforms) -> dict[str, Tensor]:
        """Head outputs averaged over test-time transforms, in the original frame.

        ``transforms``: ``(shift_deg, flip)`` pairs (:data:`pfs_cli.tta.TTA_TRANSFORMS`);
        ``shape_features[k]``: the shape feature of the shape under transform k (None for encoder
        'none'). The image side runs once per mirror state; one transform is a plain forward.
        """
        from .decode import average_outputs, untransform_outputs

        outs, query = [], {}
        for (shift_deg, flip), feature in zip(transforms, shape_features, strict=True):
            flip = bool(flip)
            if flip not in query:
                query[flip] = self.encode_query(images.flip(-1) if flip else images)
            out = self.forward_encoded(query[flip], feature)
            outs.append(untransform_outputs(out, float(shift_deg), flip, self.config))
        return average_outputs(outs) if len(outs) > 1 else outs[0]

    def forward_full(self, images: Tensor, shape: Tensor | None) -> dict[str, Tensor]:
        """Convenience: encode the shape (views / points / None) and run :meth:`forward`."""
        return self(images, shape=shape)

    def _broadcast_shape_feature(self, shape_feature: Tensor | None, batch: int) -> Tensor:
        d = self.config.shape_feature_dim
        if shape_feature is None:
            raise ValueError(f"encoder {self.config.encoder!r} needs a shape feature (see encode_shape)")
        if shape_feature.dim() == 1:
            shape_feature = shape_feature.unsqueeze(0)
        if shape_feature.dim() != 2 or shape_feature.shape[1] != d:
            raise ValueError(f"shape feature must be [B, {d}] or [{d}], got {list(shape_feature.shape)}")
        if shape_feature.shape[0] == 1 and batch != 1:
            shape_feature = shape_feature.expand(batch, d)
        if shape_feature.shape[0] != batch:
            raise ValueError(f"shape feature batch {shape_feature.shape[0]} does not match {batch} images")
        return shape_feature

    def match_scores(self, images: Tensor, shape_feature: Tensor) -> Tensor:
        """Scaled cosine similarity of the query vs each view: [B, V].

        Both through ``render_encoder`` (match_encoder 'views') or through ``match_encoder``
        (spatial features, compared after removing their mean over the views).
        """
        return self._match_logits(self._match_query_feature(images), shape_feature)

    def _match_query_feature(self, images: Tensor) -> Tensor:
        cfg = self.config
        if cfg.match_encoder == "effnet_lite0":
            return self.match_encoder(images)
        query = F.interpolate(images, size=(cfg.view_size_px, cfg.view_size_px), mode="bilinear",
                              align_corners=False, antialias=True)
        return self.shape_encoder.render_encoder(normalise_images(query, cfg.view_norm))

    def _match_logits(self, query_feature: Tensor, shape_feature: Tensor) -> Tensor:
        cfg = self.config
        if cfg.match_encoder == "effnet_lite0":
            view_features = shape_feature[:, cfg.concat_shape_dim:].reshape(
                shape_feature.shape[0], cfg.n_views, cfg.match_feature_dim)
            cos = F.cosine_similarity(query_feature.unsqueeze(1).to(view_features.dtype), view_features, dim=2)
            return (cos - cos.mean(1, keepdim=True)) * self.match_encoder.log_scale.exp()
        view_features = shape_feature.reshape(shape_feature.shape[0], cfg.n_views, cfg.view_feature_dim)
        cos = F.cosine_similarity(query_feature.unsqueeze(1).to(view_features.dtype), view_features, dim=2)
        return cos * self.match_log_scale.exp()

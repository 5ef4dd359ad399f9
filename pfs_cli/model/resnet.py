"""ResNet-18 with torchvision's parameter names and a configurable base width.

Parameter names match ``torchvision.models.resnet18`` (and hence the original
PoseFromShape checkpoints): ``conv1`` (no bias), ``bn1``, ``layer1``..``layer4``
with blocks ``0`` and ``1`` holding ``conv1, bn1, conv2, bn2``, a
``downsample.0`` (1x1 conv) / ``downsample.1`` (BN) in block 0 of
``layer2``..``layer4``, then ``fc``. ``relu``, ``maxpool`` and ``avgpool`` have
no parameters.

``base_width`` is the channel count of ``conv1`` and ``layer1`` (64 =
torchvision / the paper; 32 = the pfs CPU default). Stages have ``w, 2w, 4w,
8w`` channels, so ``fc`` takes ``8 * base_width`` features (512 at width 64).

Any input size works (adaptive average pool). Channels-last: call
``model.to(memory_format=torch.channels_last)``; the forward pass then converts
its input to channels-last too.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class BasicBlock(nn.Module):
    """Two 3x3 convs with BN and a residual connection (torchvision's ``BasicBlock``)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def fold_batch_norms(self) -> None:
        """Inference only: each batch norm folded into its convolution
        (:func:`pfs_cli.model.efficientnet.fold_batch_norms`)."""
        from .efficientnet import fold_pairs

        fold_pairs(self, [("conv1", "bn1"), ("conv2", "bn2")])
        if self.downsample is not None and isinstance(self.downsample[-1], nn.BatchNorm2d):
            fold_pairs(self.downsample, [("0", "1")])

    def forward(self, x: Tensor) -> Tensor:
        """[B, C_in, H, W] -> [B, C_out, H / stride, W / stride]."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18: [B, 3, H, W] images -> [B, out_dim] features (``fc`` output, no activation)."""

    def __init__(self, out_dim: int, base_width: int = 64, in_channels: int = 3):
        super().__init__()
        if base_width < 1 or out_dim < 1:
            raise ValueError(f"base_width and out_dim must be positive, got {base_width}, {out_dim}")
        w = int(base_width)
        self.base_width = w
        self.conv1 = nn.Conv2d(in_channels, w, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._stage(w, w, stride=1)
        self.layer2 = self._stage(w, 2 * w, stride=2)
        self.layer3 = self._stage(2 * w, 4 * w, stride=2)
        self.layer4 = self._stage(4 * w, 8 * w, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(8 * w, out_dim)
        self._init_weights()

    @property
    def feature_dim(self) -> int:
        """Width of the pooled feature fed to ``fc`` (``8 * base_width``)."""
        return 8 * self.base_width

    @staticmethod
    def _stage(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
        return nn.Sequential(BasicBlock(in_channels, out_channels, stride), BasicBlock(out_channels, out_channels, 1))

    def _init_weights(self) -> None:
        # torchvision's initialisation.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def fold_batch_norms(self) -> None:
        """Inference only: the stem's batch norm folded (the blocks fold their own)."""
        from .efficientnet import fold_pairs

        fold_pairs(self, [("conv1", "bn1")])

    def forward_features(self, x: Tensor) -> Tensor:
        """[B, 3, H, W] -> pooled features [B, 8 * base_width]."""
        if self.conv1.weight.is_contiguous(memory_format=torch.channels_last) and x.dim() == 4:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)

    def forward(self, x: Tensor) -> Tensor:
        """[B, 3, H, W] -> [B, out_dim]."""
        return self.fc(self.forward_features(x))

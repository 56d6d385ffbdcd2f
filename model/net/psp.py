"""PSPNet pieces of the FFB6D RGB branch: pyramid pooling and the up-sampling stages.

- :class:`PyramidPooling` (Zhao et al., PSPNet): adaptive average pooling to b x b bins
  (1, 2, 3, 6), a 1x1 convolution per bin (no bias), bilinear up-sampling back to the input size,
  concatenation with the input and a 1x1 bottleneck convolution (with bias) + ReLU.
- :class:`UpStage`: x2 bilinear up-sampling + 3x3 convolution + BatchNorm + PReLU.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PyramidPooling(nn.Module):
    """(B, C, h, w) -> (B, out_channels, h, w)."""

    def __init__(self, in_channels: int, out_channels: int, bins=(1, 2, 3, 6)):
        super().__init__()
        self.bins = tuple(bins)
        self.stages = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(b), nn.Conv2d(in_channels, in_channels, 1, bias=False))
            for b in self.bins
        )
        self.bottleneck = nn.Conv2d(in_channels * (len(self.bins) + 1), out_channels, 1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        priors = [F.interpolate(stage(x), size=(h, w), mode="bilinear", align_corners=False)
                  for stage in self.stages]
        return self.relu(self.bottleneck(torch.cat(priors + [x], dim=1)))


class UpStage(nn.Module):
    """PSPNet up-sampling stage: (B, C_in, h, w) -> (B, C_out, 2h, 2w)."""

    def __init__(self, in_channels: int, out_channels: int, bn_momentum: float = 0.1,
                 bn_eps: float = 1e-5):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.bn = nn.BatchNorm2d(out_channels, eps=bn_eps, momentum=bn_momentum)
        self.act = nn.PReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        return self.act(self.bn(self.conv(x)))

"""RandLA-Net building blocks (Hu et al., CVPR 2020) as FFB6D uses them, in pure PyTorch.

Tensors are channels-first: point features (B, C, N), neighbourhood features (B, C, N, K),
point coordinates (B, N, 3) as the pipeline delivers them. Every neighbour look-up is a
``torch.gather`` on precomputed KNN indices (no compiled ops).

- :class:`SharedMLP`: 1x1 convolution (no bias when BatchNorm follows) + BN + activation.
- :class:`LocalSpatialEncoding`: per neighbour [distance, p_i - p_k, p_i, p_k] (10 channels)
  -> shared MLP.
- :class:`AttentivePooling`: softmax scores over the K neighbours from a bias-free 1x1
  convolution, weighted sum, shared MLP.
- :class:`LocalFeatureAggregation`: two rounds of (LocSE, attentive pooling), the second round
  reusing the first round's spatial encoding through a second MLP (as the official code).
- :class:`DilatedResidualBlock`: MLP(d_in -> d/2), LFA -> d, MLP(d -> 2d), shortcut
  MLP(d_in -> 2d), leaky ReLU(0.2).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def gather_neighbors(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, C, N) features at (B, M, K) int64 indices into N -> (B, C, M, K)."""
    b, c, _ = features.shape
    m, k = index.shape[1], index.shape[2]
    flat = index.reshape(b, 1, m * k).expand(b, c, m * k)
    return torch.gather(features, 2, flat).view(b, c, m, k)


def max_pool_neighbors(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Gather (B, C, N) at (B, M, K) indices and max-pool over K -> (B, C, M)."""
    return gather_neighbors(features, index).amax(dim=3)


def nearest_interpolate(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, C, N) features at (B, M, 1) nearest indices -> (B, C, M)."""
    return gather_neighbors(features, index).squeeze(3)


class SharedMLP(nn.Sequential):
    """Shared (1x1) layer on (B, C, N) (``dim=1``) or (B, C, N, K) (``dim=2``) tensors.

    ``act``: "relu", "leaky" (slope 0.2) or None. With ``bn`` the convolution has no bias.
    """

    def __init__(self, in_channels: int, out_channels: int, dim: int = 1, bn: bool = True,
                 act: str | None = "relu", bn_momentum: float = 0.1, bn_eps: float = 1e-5):
        conv = (nn.Conv1d if dim == 1 else nn.Conv2d)(in_channels, out_channels, 1, bias=not bn)
        mods = [conv]
        if bn:
            mods.append((nn.BatchNorm1d if dim == 1 else nn.BatchNorm2d)(
                out_channels, eps=bn_eps, momentum=bn_momentum))
        if act == "relu":
            mods.append(nn.ReLU(inplace=True))
        elif act == "leaky":
            mods.append(nn.LeakyReLU(0.2, inplace=True))
        elif act is not None:
            raise ValueError(f"unknown activation {act!r}")
        super().__init__(*mods)
        nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
        if conv.bias is not None:
            nn.init.zeros_(conv.bias)


def relative_position_encoding(xyz: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) points, (B, N, K) neighbour indices -> (B, 10, N, K):
    [|p_i - p_k|, p_i - p_k, p_i, p_k]."""
    pts = xyz.transpose(1, 2)  # (B, 3, N)
    nb = gather_neighbors(pts, neighbors)  # (B, 3, N, K)
    center = pts.unsqueeze(3).expand_as(nb)
    rel = center - nb
    dist = torch.linalg.vector_norm(rel, dim=1, keepdim=True)
    return torch.cat([dist, rel, center, nb], dim=1)


class AttentivePooling(nn.Module):
    """(B, C_in, N, K) -> (B, C_out, N): softmax-weighted sum over K, then a shared MLP."""

    def __init__(self, in_channels: int, out_channels: int, **bn):
        super().__init__()
        self.score = nn.Conv2d(in_channels, in_channels, 1, bias=False)
        self.mlp = SharedMLP(in_channels, out_channels, dim=1, **bn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weights = torch.softmax(self.score(x), dim=3)
        return self.mlp((x * weights).sum(dim=3))


class LocalFeatureAggregation(nn.Module):
    """(B, d/2, N) features -> (B, d, N) with two LocSE + attentive pooling rounds."""

    def __init__(self, d_out: int, **bn):
        super().__init__()
        half = d_out // 2
        self.pos_mlp1 = SharedMLP(10, half, dim=2, **bn)
        self.pool1 = AttentivePooling(d_out, half, **bn)
        self.pos_mlp2 = SharedMLP(half, half, dim=2, **bn)
        self.pool2 = AttentivePooling(d_out, d_out, **bn)

    def forward(self, features, xyz, neighbors):
        pos = self.pos_mlp1(relative_position_encoding(xyz, neighbors))  # (B, d/2, N, K)
        x = self.pool1(torch.cat([gather_neighbors(features, neighbors), pos], dim=1))
        pos = self.pos_mlp2(pos)
        return self.pool2(torch.cat([gather_neighbors(x, neighbors), pos], dim=1))


class DilatedResidualBlock(nn.Module):
    """RandLA-Net encoder block: (B, d_in, N) -> (B, 2 * d_out, N)."""

    def __init__(self, d_in: int, d_out: int, **bn):
        super().__init__()
        self.mlp1 = SharedMLP(d_in, d_out // 2, **bn)
        self.lfa = LocalFeatureAggregation(d_out, **bn)
        self.mlp2 = SharedMLP(d_out, 2 * d_out, act=None, **bn)
        self.shortcut = SharedMLP(d_in, 2 * d_out, act=None, **bn)

    def forward(self, features, xyz, neighbors):
        x = self.mlp2(self.lfa(self.mlp1(features), xyz, neighbors))
        return F.leaky_relu(x + self.shortcut(features), negative_slope=0.2)

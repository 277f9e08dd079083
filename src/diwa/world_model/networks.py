"""Building blocks of the world model: MLPs, symlog, per-modality encoders and decoders."""
from __future__ import annotations

import torch
from torch import nn

from diwa import nn as diwa_nn


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|): compresses large magnitudes, identity-like near zero."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of `symlog`."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int = 2) -> nn.Sequential:
    """`layers` hidden Linear-LayerNorm-SiLU blocks, then a linear head."""
    return diwa_nn.mlp(in_dim, [hidden] * layers, out_dim, act=nn.SiLU, norm=True)


STD_FLOOR = 0.01  # 1 cm, 0.01 rad: smaller spreads are physics jitter, not signal worth amplifying


class VectorNormalizer(nn.Module):
    """Standardises a vector observation with dataset statistics kept in the checkpoint, then symlog."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, data: torch.Tensor) -> None:
        """Set mean and std from data (N, D)."""
        self.mean.copy_(data.mean(0))
        self.std.copy_(data.std(0).clamp_min(STD_FLOOR))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return symlog((x - self.mean) / self.std)

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Back to observation units."""
        return symexp(y) * self.std + self.mean


class ImageEncoder(nn.Module):
    """CNN for (..., H, W, 3) uint8 images (H = W = 64 or 32): four stride-2 convs, then flatten."""

    def __init__(self, depth: int, size: int) -> None:
        super().__init__()
        chans = [3, depth, 2 * depth, 4 * depth, 8 * depth]
        convs: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            convs += [nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(1, cout), nn.SiLU()]
        self.net = nn.Sequential(*convs, nn.Flatten())
        self.out_dim = 8 * depth * (size // 16) ** 2

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0 - 0.5  # (N, 3, H, W)
        return self.net(x).reshape(*lead, -1)


class ImageDecoder(nn.Module):
    """Transposed CNN from features to (..., H, W, 3) images in [-0.5, 0.5]."""

    def __init__(self, feat_dim: int, depth: int, size: int) -> None:
        super().__init__()
        self.depth, self.base = depth, size // 16
        self.fc = nn.Linear(feat_dim, 8 * depth * self.base ** 2)
        chans = [8 * depth, 4 * depth, 2 * depth, depth]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(1, cout), nn.SiLU()]
        layers.append(nn.ConvTranspose2d(depth, 3, 4, stride=2, padding=1))
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        lead = feat.shape[:-1]
        x = self.fc(feat.reshape(-1, feat.shape[-1])).reshape(-1, 8 * self.depth, self.base, self.base)
        return self.net(x).permute(0, 2, 3, 1).reshape(*lead, self.base * 16, self.base * 16, 3)

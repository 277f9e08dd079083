"""Dataset normalisers kept as buffers (so they travel in the state_dict): actions to [-1, 1], features to z-scores."""
from __future__ import annotations

import torch
from torch import nn

RANGE_FLOOR = 1e-4  # half-range below which an action dimension counts as constant
STD_FLOOR = 1e-2  # feature stds below this are not amplified further


class MinMaxNormalizer(nn.Module):
    """Per-dimension affine map of [low, high] onto [-1, 1] (identity until fitted)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("low", -torch.ones(dim))
        self.register_buffer("high", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        """Set low and high from data (..., dim)."""
        flat = data.reshape(-1, data.shape[-1]).to(self.low)
        self.low.copy_(flat.min(0).values)
        self.high.copy_(flat.max(0).values)

    def _center_half(self) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.high + self.low) / 2, ((self.high - self.low) / 2).clamp_min(RANGE_FLOOR)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        center, half = self._center_half()
        return (x - center) / half

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Back to data units."""
        center, half = self._center_half()
        return y * half + center


class StandardNormalizer(nn.Module):
    """Per-dimension (x - mean) / std with the std floored at `std_floor` (identity until fitted)."""

    def __init__(self, dim: int, std_floor: float = STD_FLOOR) -> None:
        super().__init__()
        self.std_floor = std_floor
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        """Set mean and std from data (..., dim)."""
        flat = data.reshape(-1, data.shape[-1]).to(self.mean)
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0, unbiased=False).clamp_min(self.std_floor) if flat.shape[0] > 1
                       else torch.ones_like(self.std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Back to data units."""
        return y * self.std + self.mean

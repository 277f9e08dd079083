"""The one MLP builder every network uses: hidden Linear[-LayerNorm]-activation blocks, then a linear head."""
from __future__ import annotations

from typing import Callable, Sequence

from torch import nn


def mlp(in_dim: int, widths: Sequence[int], out_dim: int, act: Callable[[], nn.Module] = nn.SiLU,
        norm: bool = False) -> nn.Sequential:
    """(..., in_dim) -> (..., out_dim): a Linear[-LayerNorm]-act block per hidden width, then a Linear head."""
    blocks: list[nn.Module] = []
    dim = in_dim
    for width in widths:
        blocks += [nn.Linear(dim, width), *([nn.LayerNorm(width)] if norm else []), act()]
        dim = width
    blocks.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*blocks)

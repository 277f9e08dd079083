"""The one MLP builder every network uses (hidden Linear[-LayerNorm]-activation blocks, then a linear head), and Mish."""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import nn
from torch.autograd.function import once_differentiable

MISH_LINEAR_ABOVE = 20.0  # above this x, Mish(x) = x to float precision (and e^2x would overflow float32 at ~44)


class _MishFunction(torch.autograd.Function):
    """Mish with one exp: tanh(softplus(x)) = n / (n + 2), n = e^x (e^x + 2) = (1 + e^x)^2 - 1.

    The slope is made in the forward pass, only when a gradient is wanted, and saved in place of x, so the backward
    pass is one multiply; in-place ops keep the temporaries few (these elementwise passes are bound by memory, not FLOPs).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        xc = x.clamp(max=MISH_LINEAR_ABOVE)
        e = torch.exp(xc)
        n = e.add(2.0).mul_(e)
        inv = n.add(2.0).reciprocal_()
        t = n.mul_(inv)  # tanh(softplus(x)): 1.0 above the clamp, so x passes unchanged
        if ctx.needs_input_grad[0]:
            # d/dx = tanh(sp) + x sigmoid(x) (1 - tanh(sp)^2) = t + 4 x e (1 + e) / (n + 2)^2; the clamped x keeps
            # the second term ~1e-16 above the clamp, where the true slope is 1 to float precision
            ctx.save_for_backward(e.add(1.0).mul_(e).mul_(inv).mul_(inv).mul_(xc).mul_(4.0).add_(t))
        return t.mul_(x)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (slope,) = ctx.saved_tensors
        return grad * slope


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish(x) = x tanh(softplus(x)), elementwise: torch's F.mish to float noise, one exp instead of three ops."""
    return _MishFunction.apply(x)


class Mish(nn.Module):
    """The Mish activation of every diffusion backbone and critic (diwa.nn.mish; not bit-identical to nn.Mish)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Mish of x, any shape."""
        return mish(x)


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

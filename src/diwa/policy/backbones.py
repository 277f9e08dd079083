"""Denoisers eps(x_t, t, cond) for action chunks: residual MLP, 1-D temporal U-Net and transformer.

Every backbone maps x_t (B, Ta, A) normalised noisy actions, t (B,) long timesteps and cond (B, To*D)
normalised, flattened features to an epsilon prediction (B, Ta, A). No dropout or batch statistics
anywhere, so train and eval mode compute the same function (PPO log-probabilities rely on it).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

if TYPE_CHECKING:
    from diwa.config import PolicyConfig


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
    """The Mish activation of every diffusion backbone, the planner and the critic (mish; not bit-identical to nn.Mish)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Mish of x, any shape."""
        return mish(x)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer-style sin/cos features of timesteps t (B,) -> (B, dim); dim must be even."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    args = t.float()[:, None] * freqs[None]  # (B, half)
    return torch.cat([args.sin(), args.cos()], dim=-1)


class TimeEmbedding(nn.Module):
    """Sinusoidal timestep features followed by a small Mish MLP; (B,) -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding size must be even, got {dim}")
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), Mish(), nn.Linear(2 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t, self.dim))


# ---------------------------------------------------------------- residual MLP


class ResidualBlock(nn.Module):
    """x -> skip(x) + Linear(Mish(Linear(Mish(x)))), skip a projection when the width changes."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.body = nn.Sequential(Mish(), nn.Linear(in_dim, out_dim), Mish(), nn.Linear(out_dim, out_dim))
        self.skip = nn.Identity() if in_dim == out_dim else nn.Linear(in_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.body(x)


class ResidualMLP(nn.Module):
    """Linear to hidden[0], residual blocks through the other widths, then Mish and a linear head."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int) -> None:
        super().__init__()
        self.inp = nn.Linear(in_dim, hidden[0])
        self.blocks = nn.Sequential(*[ResidualBlock(a, b) for a, b in pairwise(hidden)])
        self.out = nn.Sequential(Mish(), nn.Linear(hidden[-1], out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.after_input(self.inp(x))

    def after_input(self, h: torch.Tensor) -> torch.Tensor:
        """Everything after the input layer: (B, hidden[0]) -> (B, out_dim)."""
        return self.out(self.blocks(h))


class Denoiser(nn.Module):
    """A backbone's work on the condition (`condition`, once per chain: it is the same at every denoising step)
    kept apart from each step's (`denoise`); forward(x, t, cond) = denoise(x, t, condition(cond))."""

    def condition(self, cond: torch.Tensor) -> torch.Tensor:
        """What every denoising step reads of cond (B, To*D); by default cond itself."""
        return cond

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """The predicted noise (B, Ta, A) of chunks x (B, Ta, A) at timesteps t (B,), given ctx = condition(cond)."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, t, self.condition(cond))


class MLPDenoiser(Denoiser):
    """DPPO-style denoiser: residual MLP on concat(flattened x_t, t-embedding, cond).

    The input layer is applied in three column blocks, x_t, t and cond, so that the cond block (plus the bias) is
    computed once per chain (`condition`) instead of at each of the K steps: the same sum, not the same float order.
    """

    def __init__(self, action_dim: int, chunk: int, cond_dim: int, hidden: Sequence[int], time_dim: int = 32) -> None:
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.time = TimeEmbedding(time_dim)
        self.net = ResidualMLP(chunk * action_dim + time_dim + cond_dim, hidden, chunk * action_dim)
        self._x_end, self._t_end = chunk * action_dim, chunk * action_dim + time_dim  # column blocks of net.inp

    def condition(self, cond: torch.Tensor) -> torch.Tensor:
        """The input layer's cond block plus its bias: (B, To*D) -> (B, hidden[0])."""
        return F.linear(cond, self.net.inp.weight[:, self._t_end:], self.net.inp.bias)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        w = self.net.inp.weight
        h = F.linear(x.flatten(1), w[:, :self._x_end]) + F.linear(self.time(t), w[:, self._x_end:self._t_end]) + ctx
        return self.net.after_input(h).reshape(x.shape)  # (B, Ta, A)


# ---------------------------------------------------------------- 1-D temporal U-Net


def _groups(channels: int, wanted: int = 8) -> int:
    return math.gcd(channels, wanted)


class ConvBlock(nn.Sequential):
    """Conv1d (same length) -> GroupNorm -> Mish over (B, C, L)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3) -> None:
        super().__init__(nn.Conv1d(in_ch, out_ch, kernel, padding=kernel // 2), nn.GroupNorm(_groups(out_ch), out_ch),
                         Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks, the first modulated by a per-channel scale and bias from the conditioning vector."""

    def __init__(self, in_ch: int, out_ch: int, film_dim: int, kernel: int = 3) -> None:
        super().__init__()
        self.block1, self.block2 = ConvBlock(in_ch, out_ch, kernel), ConvBlock(out_ch, out_ch, kernel)
        self.film = nn.Sequential(Mish(), nn.Linear(film_dim, 2 * out_ch))
        self.skip = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)  # (B, C, L)
        scale, bias = self.film(c).unsqueeze(-1).chunk(2, dim=1)  # (B, C, 1) each
        h = self.block2(h * (1 + scale) + bias)
        return h + self.skip(x)


class UNet1DDenoiser(Denoiser):
    """Temporal U-Net over the chunk axis with FiLM conditioning on concat(t-embedding, cond).

    One level per entry of `dims`, a stride-2 downsample between levels. Upsampling interpolates to
    the skip connection's length, so any chunk length works (length 1 stays 1 when downsampled).
    """

    def __init__(self, action_dim: int, chunk: int, cond_dim: int, dims: Sequence[int] = (64, 128),
                 time_dim: int = 32, kernel: int = 3) -> None:
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.time = TimeEmbedding(time_dim)
        film = time_dim + cond_dim
        dims = list(dims)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        ch = action_dim
        for i, d in enumerate(dims):
            self.down.append(nn.ModuleList([FiLMResBlock(ch, d, film, kernel), FiLMResBlock(d, d, film, kernel)]))
            if i < len(dims) - 1:
                self.downsample.append(nn.Conv1d(d, d, 3, stride=2, padding=1))
            ch = d
        self.mid = nn.ModuleList([FiLMResBlock(ch, ch, film, kernel), FiLMResBlock(ch, ch, film, kernel)])
        self.upconv = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in reversed(range(len(dims))):
            if i < len(dims) - 1:
                self.upconv.append(nn.Conv1d(ch, dims[i], 3, padding=1))
                ch = dims[i]
            self.up.append(nn.ModuleList([FiLMResBlock(ch + dims[i], dims[i], film, kernel),
                                          FiLMResBlock(dims[i], dims[i], film, kernel)]))
            ch = dims[i]
        self.head = nn.Sequential(ConvBlock(ch, ch, kernel), nn.Conv1d(ch, action_dim, 1))

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.time(t), ctx], dim=-1)  # (B, time + To*D)
        h = x.transpose(1, 2)  # (B, A, Ta)
        skips = []
        for i, (res_a, res_b) in enumerate(self.down):
            h = res_b(res_a(h, c), c)
            skips.append(h)
            if i < len(self.downsample):
                h = self.downsample[i](h)
        for block in self.mid:
            h = block(h, c)
        for j, (res_a, res_b) in enumerate(self.up):
            skip = skips.pop()
            if j > 0:
                h = self.upconv[j - 1](F.interpolate(h, size=skip.shape[-1], mode="nearest"))
            h = res_b(res_a(torch.cat([h, skip], dim=1), c), c)
        return self.head(h).transpose(1, 2)  # (B, Ta, A)


# ---------------------------------------------------------------- transformer


class TransformerDenoiser(Denoiser):
    """Action tokens (one per chunk step) attend to each other and, by cross-attention, to a memory of
    condition tokens: one from the t-embedding and one per observation frame (no causal masks)."""

    def __init__(self, action_dim: int, chunk: int, cond_dim: int, obs_horizon: int = 1, d_model: int = 128,
                 heads: int = 4, layers: int = 2, time_dim: int = 32) -> None:
        super().__init__()
        if cond_dim % obs_horizon:
            raise ValueError(f"cond_dim {cond_dim} is not a multiple of obs_horizon {obs_horizon}")
        self.chunk, self.action_dim, self.obs_horizon = chunk, action_dim, obs_horizon
        self.time = nn.Sequential(TimeEmbedding(time_dim), nn.Linear(time_dim, d_model))
        self.obs_proj = nn.Linear(cond_dim // obs_horizon, d_model)
        self.act_proj = nn.Linear(action_dim, d_model)
        self.act_pos = nn.Parameter(0.02 * torch.randn(1, chunk, d_model))
        self.mem_pos = nn.Parameter(0.02 * torch.randn(1, 1 + obs_horizon, d_model))
        layer = nn.TransformerDecoderLayer(d_model, heads, 4 * d_model, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, action_dim))

    def condition(self, cond: torch.Tensor) -> torch.Tensor:
        """The observation tokens (B, To, d) of cond (B, To*D)."""
        return self.obs_proj(cond.reshape(cond.shape[0], self.obs_horizon, -1))

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        batch, ta = x.shape[:2]
        tokens = self.act_proj(x) + self.act_pos[:, :ta]  # (B, Ta, d)
        obs = ctx  # (B, To, d)
        memory = torch.cat([self.time(t)[:, None], obs], dim=1) + self.mem_pos  # (B, 1 + To, d)
        return self.head(self.decoder(tokens, memory))  # (B, Ta, A)


def make_backbone(cfg: PolicyConfig, cond_dim: int, action_dim: int) -> nn.Module:
    """The denoiser named by cfg.backbone; cond_dim is the per-frame feature size D (it sees To*D)."""
    flat = cfg.obs_horizon * cond_dim
    if cfg.backbone == "mlp":
        return MLPDenoiser(action_dim, cfg.chunk, flat, cfg.hidden, cfg.time_dim)
    if cfg.backbone == "unet1d":
        return UNet1DDenoiser(action_dim, cfg.chunk, flat, cfg.unet_dims, cfg.time_dim)
    if cfg.backbone == "transformer":
        return TransformerDenoiser(action_dim, cfg.chunk, flat, cfg.obs_horizon, cfg.transformer_dim,
                                   cfg.transformer_heads, cfg.transformer_layers, cfg.time_dim)
    raise ValueError(f"no denoiser for backbone {cfg.backbone!r} (allowed: mlp, unet1d, transformer)")

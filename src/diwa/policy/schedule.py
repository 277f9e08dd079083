"""DDPM noise schedule: betas, forward noising, posterior q(x_{t-1} | x_t, x_0) and DDIM steps.

Conventions follow diffusers' `DDPMScheduler` / `DDIMScheduler` (epsilon prediction): timestep t in
0..K-1 indexes `alphas_cumprod[t]`, sampling starts from pure noise at t = K-1 and the last step
(t = 0) produces the clean sample x_0.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from torch import nn

MAX_BETA = 0.999  # diffusers' cap on the cosine betas (the last cosine beta would otherwise be 1)
LOG_VAR_FLOOR = 1e-20  # the posterior variance is clamped here before the log (it is 0 at t = 0)
LINEAR_BETA_START, LINEAR_BETA_END = 1e-4, 0.02  # Ho et al.'s range for 1000 steps, rescaled to K


def cosine_betas(steps: int, max_beta: float = MAX_BETA) -> torch.Tensor:
    """Betas of the cosine schedule (Nichol & Dhariwal), as diffusers' "squaredcos_cap_v2"; (K,) float64."""
    def alpha_bar(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1.0 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta) for i in range(steps)]
    return torch.tensor(betas, dtype=torch.float64)


def linear_betas(steps: int, beta_start: float | None = None, beta_end: float | None = None) -> torch.Tensor:
    """Linearly spaced betas, as diffusers' "linear"; (K,) float64.

    Without explicit bounds the DDPM range 1e-4..0.02 for 1000 steps is rescaled by 1000 / K (as in
    Improved DDPM), so that a short chain still ends near pure noise; betas are capped at MAX_BETA.
    """
    scale = 1000.0 / steps
    start = LINEAR_BETA_START * scale if beta_start is None else beta_start
    end = LINEAR_BETA_END * scale if beta_end is None else beta_end
    return torch.linspace(start, end, steps, dtype=torch.float64).clamp(max=MAX_BETA)


def ddim_timesteps(steps: int, ddim_steps: int) -> list[int]:
    """DDIM timesteps in denoising order with diffusers' "trailing" spacing (the first is always K-1)."""
    if not 1 <= ddim_steps <= steps:
        raise ValueError(f"ddim_steps must be in 1..{steps}, got {ddim_steps}")
    return (np.round(np.arange(steps, 0, -steps / ddim_steps)).astype(np.int64) - 1).tolist()


def _at(buf: torch.Tensor, t: torch.Tensor, ndim: int) -> torch.Tensor:
    """buf[t] reshaped to (B, 1, ..., 1) so it broadcasts against a tensor with `ndim` dims."""
    return buf[t].reshape(-1, *([1] * (ndim - 1)))


class NoiseSchedule(nn.Module):
    """DDPM schedule tensors as (non-persistent) buffers, so they follow the module's device."""

    def __init__(self, steps: int, schedule: Literal["cosine", "linear"] = "cosine",
                 clip: float | torch.Tensor | None = 1.0) -> None:
        """clip bounds x_0 at every step: one float, a per-dimension tensor (broadcast over the last axis), or None."""
        super().__init__()
        if schedule == "cosine":
            betas = cosine_betas(steps)
        elif schedule == "linear":
            betas = linear_betas(steps)
        else:
            raise ValueError(f"unknown schedule {schedule!r} (allowed: cosine, linear)")
        self.steps = steps
        if isinstance(clip, torch.Tensor):  # a buffer, so the bound follows the module's device
            self.register_buffer("clip", clip.float(), persistent=False)
        else:
            self.clip = clip
        alphas = 1.0 - betas
        ac = torch.cumprod(alphas, 0)
        ac_prev = torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
        post_var = betas * (1.0 - ac_prev) / (1.0 - ac)  # "fixed_small": exactly 0 at t = 0
        tensors = {
            "betas": betas, "alphas": alphas, "alphas_cumprod": ac, "alphas_cumprod_prev": ac_prev,
            "sqrt_alphas_cumprod": ac.sqrt(), "sqrt_one_minus_alphas_cumprod": (1.0 - ac).sqrt(),
            "posterior_variance": post_var,
            "posterior_log_variance_clipped": post_var.clamp_min(LOG_VAR_FLOOR).log(),
            "posterior_mean_coef1": betas * ac_prev.sqrt() / (1.0 - ac),  # multiplies x_0
            "posterior_mean_coef2": (1.0 - ac_prev) * alphas.sqrt() / (1.0 - ac),  # multiplies x_t
        }
        for name, value in tensors.items():
            self.register_buffer(name, value.float(), persistent=False)

    def _t(self, t: torch.Tensor | int, batch: int) -> torch.Tensor:
        if isinstance(t, int):
            return torch.full((batch,), t, dtype=torch.long, device=self.betas.device)
        t = t.to(device=self.betas.device, dtype=torch.long)
        return t.expand(batch) if t.ndim == 0 else t

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor | int, noise: torch.Tensor) -> torch.Tensor:
        """Forward noising x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) noise; x0, noise (B, ...)."""
        t = self._t(t, x0.shape[0])
        nd = x0.ndim
        return _at(self.sqrt_alphas_cumprod, t, nd) * x0 + _at(self.sqrt_one_minus_alphas_cumprod, t, nd) * noise

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor | int, eps: torch.Tensor) -> torch.Tensor:
        """x_0 implied by an epsilon prediction (not clipped)."""
        t = self._t(t, x_t.shape[0])
        return (x_t - _at(self.sqrt_one_minus_alphas_cumprod, t, x_t.ndim) * eps) / _at(
            self.sqrt_alphas_cumprod, t, x_t.ndim)

    def posterior(self, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor | int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean, variance and clipped log variance of q(x_{t-1} | x_t, x_0); variances as (B, 1, ...)."""
        t = self._t(t, x_t.shape[0])
        mean = _at(self.posterior_mean_coef1, t, x_t.ndim) * x0 + _at(self.posterior_mean_coef2, t, x_t.ndim) * x_t
        return (mean, _at(self.posterior_variance, t, x_t.ndim),
                _at(self.posterior_log_variance_clipped, t, x_t.ndim))

    def ddpm_step(self, x_t: torch.Tensor, t: torch.Tensor | int, eps: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of p(x_{t-1} | x_t) for an eps prediction, x_0 clipped to ±clip.

        The std is exp(0.5 * clipped log variance): 1e-10 rather than 0 at t = 0.
        """
        x0 = self.predict_x0(x_t, t, eps)
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        mean, _, log_var = self.posterior(x0, x_t, t)
        return mean, (0.5 * log_var).exp()

    def ddim_step(self, x_t: torch.Tensor, t: torch.Tensor | int, t_prev: torch.Tensor | int, eps: torch.Tensor, *,
                  eta: float = 0.0, noise: torch.Tensor | None = None, clipped_eps: bool = True) -> torch.Tensor:
        """One DDIM step from timestep t to t_prev (t_prev < 0: the clean sample, abar = 1).

        x_0 is clipped to ±clip; with `clipped_eps` the epsilon is re-derived from the clipped x_0
        (diffusers' use_clipped_model_output). eta > 0 adds eta * sigma_t * noise (noise required).
        """
        batch, nd = x_t.shape[0], x_t.ndim
        t = self._t(t, batch)
        t_prev = self._t(t_prev, batch)
        ac = _at(self.alphas_cumprod, t, nd)
        ac_prev = torch.where(t_prev >= 0, self.alphas_cumprod[t_prev.clamp_min(0)],
                              torch.ones_like(self.alphas_cumprod[0])).reshape(-1, *([1] * (nd - 1)))
        x0 = (x_t - (1.0 - ac).sqrt() * eps) / ac.sqrt()
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        if clipped_eps:
            eps = (x_t - ac.sqrt() * x0) / (1.0 - ac).sqrt()
        sigma = eta * ((1.0 - ac_prev) / (1.0 - ac) * (1.0 - ac / ac_prev)).sqrt()
        x_prev = ac_prev.sqrt() * x0 + (1.0 - ac_prev - sigma ** 2).clamp_min(0.0).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("ddim_step with eta > 0 needs noise")
            x_prev = x_prev + sigma * noise
        return x_prev

"""DDPM diffusion policy over action chunks, conditioned on world-model features, with the hooks DPPO needs.

Denoising order: `timesteps` = K-1, ..., 0. A chain holds K+1 normalised chunks: chain[:, 0] is the
initial noise x_K (fed to the step at timestep K-1) and chain[:, i+1] is the output of the step at
`timesteps[i]`; chain[:, K] is x_0 (not clipped; the executed action is clip(x_0) un-normalised).
An RL module can run the first K-K' steps with a frozen copy and the last K' with a tuned copy by
calling `step_distribution` (or `step_log_prob`) on `encode_cond(cond)` in its own loop.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from diwa.policy.backbones import make_backbone
from diwa.policy.base import ChunkPolicy
from diwa.policy.schedule import NoiseSchedule, ddim_timesteps

if TYPE_CHECKING:
    from diwa.config import PolicyConfig

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class DiffusionPolicy(ChunkPolicy):
    """Epsilon-prediction DDPM over normalised action chunks (B, Ta, A), x_0 clipped to [-1, 1] at every step."""

    kind = "diffusion"

    def __init__(self, cfg: PolicyConfig, cond_dim: int, action_dim: int) -> None:
        super().__init__(cfg, cond_dim, action_dim)
        self.steps = cfg.denoising_steps
        self.ddim_steps = cfg.ddim_steps
        self.schedule = NoiseSchedule(cfg.denoising_steps, cfg.schedule, clip=1.0)
        self.net = make_backbone(cfg, cond_dim, action_dim)
        self.register_buffer("timesteps", torch.arange(self.steps - 1, -1, -1), persistent=False)

    def _t(self, t: torch.Tensor | int, batch: int) -> torch.Tensor:
        if isinstance(t, int):
            return torch.full((batch,), t, dtype=torch.long, device=self.device)
        t = t.to(device=self.device, dtype=torch.long)
        return t.expand(batch) if t.ndim == 0 else t

    def loss(self, cond: torch.Tensor, actions: torch.Tensor, *,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Epsilon-prediction MSE on raw features (B, To, D) and raw chunks (B, Ta, A), t ~ U{0..K-1}."""
        cond_n, x0 = self.encode_cond(cond), self.normalize_actions(actions)
        where = generator.device if generator is not None else self.device
        t = torch.randint(0, self.steps, (x0.shape[0],), generator=generator, device=where).to(self.device)
        noise = self._noise(tuple(x0.shape), generator)
        return F.mse_loss(self.net(self.schedule.q_sample(x0, t, noise), t, cond_n), noise)

    def step_distribution(self, x_t: torch.Tensor, t: torch.Tensor | int, cond_n: torch.Tensor,
                          min_std: float = 0.0, ctx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (both (B, Ta, A)) of the Gaussian p(x_{t-1} | x_t) of DDPM step t.

        x_t are normalised chunks, cond_n = `encode_cond(cond)`. The network's x_0 is clipped to
        [-1, 1] before the posterior mean. std = sqrt(posterior variance) ("fixed_small") from the
        clipped log variance, so at t = 0 (true variance 0) it is 1e-10, then floored at `min_std`.
        ctx = `net.condition(cond_n)` when the caller has it (a chain computes it once, not at every step).
        """
        t = self._t(t, x_t.shape[0])
        ctx = self.net.condition(cond_n) if ctx is None else ctx
        mean, std = self.schedule.ddpm_step(x_t, t, self.net.denoise(x_t, t, ctx))
        return mean, std.clamp_min(min_std).expand_as(mean)

    def step_log_prob(self, x_t: torch.Tensor, x_prev: torch.Tensor, t: torch.Tensor | int, cond_n: torch.Tensor,
                      min_std: float = 0.0) -> torch.Tensor:
        """Gaussian log-density of x_t -> x_prev under `step_distribution`, AVERAGED over Ta and A; (B,)."""
        mean, std = self.step_distribution(x_t, t, cond_n, min_std)
        logp = -0.5 * ((x_prev - mean) / std) ** 2 - std.log() - _HALF_LOG_2PI  # (B, Ta, A)
        return logp.mean(dim=(1, 2))

    @torch.no_grad()
    def sample(self, cond: torch.Tensor | np.ndarray, *, generator: torch.Generator | None = None,
               ddim_steps: int | None = None, min_std: float = 0.0, noise_clip: float | None = None,
               return_chain: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Action chunks (B, Ta, A) in data units for raw features (B, To, D); never tracks gradients.

        ddim_steps None: DDPM ancestral sampling over all K steps, each step's standard normal noise
        clipped to ±noise_clip and scaled by `step_distribution`'s std (floored at min_std, also at
        t = 0). ddim_steps n: deterministic DDIM (eta 0) over n "trailing" timesteps; min_std and
        noise_clip are unused. return_chain: also the normalised chain (B, steps+1, Ta, A) from x_K to x_0.
        """
        cond_n = self.encode_cond(cond)
        ctx = self.net.condition(cond_n)  # the same at every step
        x = self._noise((cond_n.shape[0], self.chunk, self.action_dim), generator)  # x_K
        chain = [x]
        if ddim_steps is None:
            for t in self.timesteps.tolist():
                mean, std = self.step_distribution(x, t, cond_n, min_std, ctx)
                x = mean + std * self._noise(tuple(x.shape), generator, noise_clip)
                chain.append(x)
        else:
            ts = ddim_timesteps(self.steps, ddim_steps)
            for t, t_prev in zip(ts, [*ts[1:], -1], strict=True):
                eps = self.net.denoise(x, self._t(t, x.shape[0]), ctx)
                x = self.schedule.ddim_step(x, t, t_prev, eps)
                chain.append(x)
        actions = self.to_actions(x)
        return (actions, torch.stack(chain, dim=1)) if return_chain else actions

    def chain_log_prob(self, cond: torch.Tensor | np.ndarray, chain: torch.Tensor,
                       min_std: float = 0.0) -> torch.Tensor:
        """Log-probability (B, K) of every transition of a DDPM chain (B, K+1, Ta, A), column i for
        chain[:, i] -> chain[:, i+1] at timestep `timesteps[i]`, each averaged over Ta and A (as in DiWA).

        Differentiable; use the min_std the chain was sampled with.
        """
        if chain.ndim != 4 or chain.shape[1] != self.steps + 1:
            raise ValueError(f"chain must have shape (B, {self.steps + 1}, Ta, A), got {tuple(chain.shape)}")
        cond_n = self.encode_cond(cond)
        chain = chain.to(self.device)
        cols = [self.step_log_prob(chain[:, i], chain[:, i + 1], t, cond_n, min_std)
                for i, t in enumerate(self.timesteps.tolist())]
        return torch.stack(cols, dim=1)

    def act_defaults(self) -> dict[str, object]:
        """`act` samples by DDIM with cfg.ddim_steps (None: DDPM over all K steps) unless told otherwise."""
        return {"ddim_steps": self.ddim_steps}

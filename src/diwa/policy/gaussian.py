"""Behaviour-cloning baseline: an MLP regresses the normalised action chunk directly (MSE)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from diwa.policy.backbones import ResidualMLP
from diwa.policy.base import ChunkPolicy

if TYPE_CHECKING:
    from diwa.config import PolicyConfig


class GaussianPolicy(ChunkPolicy):
    """Unimodal policy: mean chunk = MLP(cond), a fixed std (min_std, default 0) at sampling; same API as diffusion."""

    kind = "gaussian"

    def __init__(self, cfg: PolicyConfig, cond_dim: int, action_dim: int) -> None:
        super().__init__(cfg, cond_dim, action_dim)
        self.net = ResidualMLP(cfg.obs_horizon * cond_dim, cfg.hidden, cfg.chunk * action_dim)

    def mean(self, cond_n: torch.Tensor) -> torch.Tensor:
        """Normalised mean chunk (B, Ta, A) for normalised flattened features (B, To*D)."""
        return self.net(cond_n).reshape(-1, self.chunk, self.action_dim)

    def loss(self, cond: torch.Tensor, actions: torch.Tensor, *,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """MSE between the predicted and the demonstrated normalised chunks (generator unused)."""
        return F.mse_loss(self.mean(self.encode_cond(cond)), self.normalize_actions(actions))

    @torch.no_grad()
    def sample(self, cond: torch.Tensor | np.ndarray, *, generator: torch.Generator | None = None,
               ddim_steps: int | None = None, min_std: float = 0.0, noise_clip: float | None = None,
               return_chain: bool = False) -> torch.Tensor:
        """Mean chunk in data units (B, Ta, A), plus min_std * clipped noise in normalised units when min_std > 0.

        ddim_steps is ignored; return_chain is not supported (no denoising chain).
        """
        if return_chain:
            raise ValueError("GaussianPolicy has no denoising chain (return_chain=True)")
        x = self.mean(self.encode_cond(cond))
        if min_std > 0:
            x = x + min_std * self._noise(tuple(x.shape), generator, noise_clip)
        return self.to_actions(x)

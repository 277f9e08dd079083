"""What every chunk policy shares: dimensions, normalisers, input checks and the numpy `act`."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from diwa.policy.normalizer import MinMaxNormalizer, StandardNormalizer

if TYPE_CHECKING:
    from diwa.config import PolicyConfig


class ChunkPolicy(nn.Module):
    """Base of the policies: cond (B, To, D) world-model features -> action chunks (B, Ta, A) in data units.

    Subclasses implement `loss(cond, actions)` and `sample(cond, ...)`; both take raw inputs and
    normalise them here (actions min/max to [-1, 1], features per-dimension z-scores).
    """

    kind = "base"

    def __init__(self, cfg: PolicyConfig, cond_dim: int, action_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.cond_dim, self.action_dim = cond_dim, action_dim
        self.obs_horizon, self.chunk = cfg.obs_horizon, cfg.chunk
        self.action_norm = MinMaxNormalizer(action_dim)
        self.cond_norm = StandardNormalizer(cond_dim)

    @property
    def device(self) -> torch.device:
        return self.action_norm.low.device

    def fit_normalizers(self, cond: torch.Tensor, actions: torch.Tensor) -> None:
        """Fit the feature and action normalisers on the training set (N, To, D) and (N, Ta, A)."""
        self.cond_norm.fit(torch.as_tensor(cond, dtype=torch.float32))
        self.action_norm.fit(torch.as_tensor(actions, dtype=torch.float32))

    def encode_cond(self, cond: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Raw features (B, To, D) -> normalised and flattened (B, To*D), on the policy's device."""
        cond = torch.as_tensor(cond, dtype=torch.float32, device=self.device)
        if cond.ndim != 3 or tuple(cond.shape[1:]) != (self.obs_horizon, self.cond_dim):
            raise ValueError(f"cond must have shape (B, {self.obs_horizon}, {self.cond_dim}), got {tuple(cond.shape)}")
        return self.cond_norm(cond).flatten(1)

    def normalize_actions(self, actions: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Raw action chunks (B, Ta, A) -> normalised to [-1, 1] by the fitted min/max."""
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != (self.chunk, self.action_dim):
            raise ValueError(f"actions must have shape (B, {self.chunk}, {self.action_dim}), "
                             f"got {tuple(actions.shape)}")
        return self.action_norm(actions)

    def to_actions(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunks (B, Ta, A) -> clipped to [-1, 1], then back to data units."""
        return self.action_norm.inverse(x.clamp(-1.0, 1.0))

    def _noise(self, shape: tuple[int, ...], generator: torch.Generator | None,
               clip: float | None = None) -> torch.Tensor:
        """Standard normal noise (drawn on the generator's device, then moved), optionally clipped to ±clip."""
        where = generator.device if generator is not None else self.device
        noise = torch.randn(shape, generator=generator, device=where).to(self.device)
        return noise.clamp(-clip, clip) if clip is not None else noise

    def loss(self, cond: torch.Tensor, actions: torch.Tensor, *,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Training loss of a batch of raw features (B, To, D) and raw action chunks (B, Ta, A)."""
        raise NotImplementedError

    def sample(self, cond: torch.Tensor, **kwargs: Any) -> Any:
        """Action chunks (B, Ta, A) in data units for raw features (B, To, D)."""
        raise NotImplementedError

    def act_defaults(self) -> dict[str, Any]:
        """The sampler settings `act` and `act_batch` use unless given (none here)."""
        return {}

    def act_batch(self, cond: torch.Tensor, **sample_kwargs: Any) -> torch.Tensor:
        """Torch features (B, To, D) -> action chunks (B, Ta, A) as `act` samples them, without autograd."""
        with torch.inference_mode():
            return self.sample(cond.float(), **{**self.act_defaults(), **sample_kwargs})

    def act(self, cond_np: np.ndarray, **sample_kwargs: Any) -> np.ndarray:
        """numpy features (B, To, D) -> numpy action chunks (B, Ta, A), float32, without autograd."""
        actions = self.act_batch(torch.as_tensor(np.asarray(cond_np), dtype=torch.float32), **sample_kwargs)
        return actions.cpu().numpy().astype(np.float32, copy=False)

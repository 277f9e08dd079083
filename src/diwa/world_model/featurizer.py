"""The frozen world model as other stages use it: filter observations into features, imagine, decode."""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from diwa.world_model.rssm import State, WorldModel


def _tensor(x: np.ndarray | torch.Tensor, device: torch.device) -> torch.Tensor:
    t = torch.as_tensor(x, device=device)
    return t if t.dtype == torch.uint8 else t.float()


class Featurizer:
    """Batched, inference-mode access to a trained WorldModel; posteriors and priors use their modes."""

    def __init__(self, model: WorldModel, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()

    @property
    def feat_dim(self) -> int:
        """Size of the features concat(h, z)."""
        return self.model.rssm.feat_dim

    def initial(self, batch: int) -> State:
        """Start state for `batch` episodes."""
        return self.model.rssm.initial(batch, self.device)

    @torch.inference_mode()
    def step(self, state: State, obs: Mapping[str, np.ndarray], prev_action: np.ndarray,
             is_first: np.ndarray) -> tuple[State, np.ndarray]:
        """Filter one frame per env: obs {key: (B, ...)}, prev_action (B, A), is_first (B,); returns features (B, D)."""
        frame = {k: _tensor(obs[k], self.device)[:, None] for k in self.model.obs_shapes}
        embed = self.model.embed(frame)[:, 0]
        post, _ = self.model.rssm.obs_step(state, _tensor(prev_action, self.device), embed,
                                           torch.as_tensor(is_first, device=self.device), sample=False)
        return post, post.features().cpu().numpy()

    @torch.inference_mode()
    def filter_batch(self, obs: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray:
        """Features of whole episodes: obs {key: (B, T, ...)}, actions (B, T, A) → (B, T, D)."""
        seq = {k: _tensor(obs[k], self.device) for k in self.model.obs_shapes}
        acts = _tensor(actions, self.device)
        is_first = torch.zeros(acts.shape[:2], dtype=torch.bool, device=self.device)
        is_first[:, 0] = True
        post, _ = self.model.rssm.observe(self.model.embed(seq), acts, is_first, sample=False)
        return post.features().cpu().numpy()

    def filter(self, obs: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray:
        """Features of one episode: obs {key: (T, ...)}, actions (T, A) → (T, D)."""
        return self.filter_batch({k: v[None] for k, v in obs.items()}, actions[None])[0]

    @torch.inference_mode()
    def imagine(self, feats: np.ndarray, actions: np.ndarray, sample: bool = False) -> np.ndarray:
        """Roll the prior from features (B, D) with actions (B, H, A) → features (B, H, D)."""
        state = self.model.rssm.split_features(_tensor(feats, self.device))
        return self.model.rssm.imagine(state, _tensor(actions, self.device), sample).features().cpu().numpy()

    @torch.inference_mode()
    def decode(self, feats: np.ndarray) -> dict[str, np.ndarray]:
        """Predicted observations for features (..., D)."""
        return {k: v.cpu().numpy() for k, v in self.model.decode(_tensor(feats, self.device)).items()}

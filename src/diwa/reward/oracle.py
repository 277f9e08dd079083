"""A privileged reward for ablations: the skill's own success oracle on the world model's decoded scene.

Not something an offline learner has in general (it needs the task's success rule and a scene
decoder), so it is never the default. It is the best any reward read from imagined states can do:
fine-tuning with it separates what the reward gets wrong from what the world model imagines wrongly.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from diwa.reward.classifier import decoded_view
from diwa.world_model.rssm import WorldModel

Oracle = Callable[[np.ndarray, np.ndarray], bool]  # (start scene (S,), scene now (S,)) -> success


def _oracle_probability(oracle: Oracle, start: np.ndarray, now: np.ndarray, device: torch.device) -> torch.Tensor:
    """1.0 where oracle(start[i], now[i]) holds, for scenes (B, S); (B,) on `device`."""
    return torch.tensor([float(oracle(s, n)) for s, n in zip(start, now)], device=device)


class StateSceneOracle:
    """P(success) in {0, 1} of imagined states: the oracle on the state's oracle dims against the start state's."""

    def __init__(self, oracle: Oracle, scene: slice | Sequence[slice]) -> None:
        parts = [scene] if isinstance(scene, slice) else list(scene)  # the oracle keys' slices, in order
        self.oracle, self.index = oracle, np.concatenate([np.arange(s.start, s.stop) for s in parts])

    @torch.no_grad()
    def probability(self, states: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """1.0 where the oracle calls states (B, S) a success from starts (B, S); (B,)."""
        index = torch.as_tensor(self.index, device=states.device)
        now = states[:, index].double().cpu().numpy()
        start = starts[:, index].double().cpu().numpy()
        return _oracle_probability(self.oracle, start, now, states.device)


class DecodedSceneOracle:
    """P(success) in {0, 1} of imagined features: the oracle on the decoded oracle keys against the decoded start's."""

    def __init__(self, model: WorldModel, oracle: Oracle, key: str | Sequence[str] = "scene") -> None:
        keys = [key] if isinstance(key, str) else list(key)
        missing = [k for k in keys if k not in model.vector_keys]
        if missing:
            raise ValueError(f"the world model decodes {model.vector_keys}, not {', '.join(map(repr, missing))}: "
                             "no scene for the oracle")
        self.model, self.oracle, self.keys = model, oracle, keys

    @torch.no_grad()
    def probability(self, feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """1.0 where the oracle calls the decoded scene of feats (B, D) a success from that of starts (B, D); (B,)."""
        now = decoded_view(self.model, feats, self.keys).double().cpu().numpy()  # (B, S)
        start = decoded_view(self.model, starts, self.keys).double().cpu().numpy()
        return _oracle_probability(self.oracle, start, now, feats.device)

"""Pessimism about imagined successes: one counts only where real successes of the skill were seen.

The state dynamics invents contact: it turns the light on while the gripper presses the table 4 cm
beside the button (measured on the base policy's real failures, bench/probes/gate_screen.py). A
success whose end-effector position is farther than `radius` from every end-effector position at
which the demos succeeded is outside the data's support, and the imagined episode ends there as a failure
(MOReL's halt on unknown states, asked only of the states that would be paid).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch


class SuccessSupport:
    """Where a skill's real successes had the end effector: positions (M, 3) and a radius (m)."""

    def __init__(self, positions: np.ndarray | torch.Tensor, radius: float, position: slice) -> None:
        positions = torch.as_tensor(np.asarray(positions), dtype=torch.float32)
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
            raise ValueError(f"success positions must be (M >= 1, 3), got {tuple(positions.shape)}")
        if radius <= 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        self.positions, self.radius, self.position = positions, radius, position

    def distance(self, states: torch.Tensor) -> torch.Tensor:
        """Distance (m) from each state's end effector (states (B, S)) to the nearest real success's: (B,)."""
        ee = states[:, self.position]  # (B, 3)
        return torch.cdist(ee, self.positions.to(ee)).amin(1)

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """Whether each state (B, S) lies within the radius of some real success: (B,) bool."""
        return self.distance(states) <= self.radius


def success_positions(observations: Sequence[dict[str, np.ndarray]], successes: Sequence[np.ndarray],
                      key: str) -> np.ndarray:
    """The end-effector xyz (first 3 dims of obs[key]) of every frame an episode's oracle marks successful: (M, 3)."""
    picked = [np.asarray(obs[key])[np.asarray(ok, bool), :3] for obs, ok in zip(observations, successes)]
    return np.concatenate(picked).astype(np.float32) if picked else np.zeros((0, 3), np.float32)

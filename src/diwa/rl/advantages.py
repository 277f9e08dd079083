"""Returns and advantages over chunk steps (GAE), and the running reward scaling PPO uses."""
from __future__ import annotations

import torch


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        ends: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout (S, B); returns (advantages, returns), both (S, B).

    `next_values[s]` is V of the observation after step s (before any reset), so a truncated episode
    bootstraps from its last state; `terminated` zeroes that bootstrap, and `ends` (terminated or
    truncated) stops the advantage from flowing across an episode boundary.
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for s in reversed(range(steps)):
        not_terminal = 1.0 - terminated[s].float()
        delta = rewards[s] + gamma * next_values[s] * not_terminal - values[s]
        running = delta + gamma * lam * (1.0 - ends[s].float()) * running
        advantages[s] = running
    return advantages, advantages + values


class RunningRewardScaler:
    """Divides rewards by the running std of the discounted return (as DPPO and SB3's VecNormalize do)."""

    def __init__(self, num_envs: int, gamma: float, epsilon: float = 1e-8) -> None:
        self.gamma, self.epsilon = gamma, epsilon
        self.returns = torch.zeros(num_envs, dtype=torch.float64)
        self.count, self.mean, self.var = 0, 0.0, 1.0

    def _update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total) / total
        self.count = total

    def __call__(self, rewards: torch.Tensor, ends: torch.Tensor) -> torch.Tensor:
        """Scale one step of rewards (B,), resetting the running return where an episode ended."""
        self.returns = self.returns * self.gamma + rewards.double().cpu()
        self._update(self.returns)
        scaled = rewards / float((self.var + self.epsilon) ** 0.5)
        self.returns[ends.cpu()] = 0.0
        return scaled

    def state_dict(self) -> dict[str, float | int]:
        """The running statistics."""
        return {"count": self.count, "mean": self.mean, "var": self.var}

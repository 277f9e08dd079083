"""Sampling fixed-length training sequences from episodes, never across an episode boundary."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diwa.data.hdf5 import Episode


@dataclass
class SequenceBatch:
    """Sequences (B, T, ...) with per-frame reset flags."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray  # (B, T, A)
    is_first: np.ndarray  # (B, T) bool: True at each sequence start and at random resets


class SequenceSampler:
    """Uniform windows of `seq_len` frames from episodes; each window lies inside one episode."""

    def __init__(self, episodes: list[Episode], seq_len: int, rng: np.random.Generator,
                 reset_prob: float = 0.0) -> None:
        self.episodes = [e for e in episodes if e.length >= seq_len]
        if not self.episodes:
            longest = max((e.length for e in episodes), default=0)
            raise ValueError(f"no episode has {seq_len} frames (longest: {longest}); lower seq_len")
        self.seq_len, self.rng, self.reset_prob = seq_len, rng, reset_prob
        starts = np.array([e.length - seq_len + 1 for e in self.episodes], dtype=np.float64)
        self.weights = starts / starts.sum()  # every valid window equally likely

    def sample(self, batch: int) -> SequenceBatch:
        """A batch of windows; the first frame of each is a reset, others reset with `reset_prob`."""
        picks = self.rng.choice(len(self.episodes), size=batch, p=self.weights)
        obs: dict[str, list[np.ndarray]] = {k: [] for k in self.episodes[0].obs}
        actions = []
        for i in picks:
            ep = self.episodes[i]
            start = int(self.rng.integers(0, ep.length - self.seq_len + 1))
            window = slice(start, start + self.seq_len)
            for k in obs:
                obs[k].append(ep.obs[k][window])
            actions.append(ep.actions[window])
        is_first = self.rng.random((batch, self.seq_len)) < self.reset_prob
        is_first[:, 0] = True
        return SequenceBatch({k: np.stack(v) for k, v in obs.items()}, np.stack(actions), is_first)


def split_episodes(num_episodes: int, val_fraction: float, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Held-out split of episode indices: (train, validation), at least one of each when possible."""
    order = rng.permutation(num_episodes)
    n_val = min(max(1, round(val_fraction * num_episodes)), num_episodes - 1) if num_episodes > 1 else 0
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())

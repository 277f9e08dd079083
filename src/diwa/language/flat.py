"""The plan-free baseline: a chunk policy (the per-skill policy's network) with the instruction as extra conditioning.

Its condition is concat(world-model features, the instruction's pooled sentence embedding) per
observation frame, so the same DiffusionPolicy (or GaussianPolicy) trains on every skill's demos
at once and `act` needs only the features and the embedding.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np


def with_instruction(cond: np.ndarray, embedding: np.ndarray) -> np.ndarray:
    """Features (N, To, D) and one embedding per row (N, E) -> the policy's condition (N, To, D + E)."""
    if cond.ndim != 3 or embedding.ndim != 2 or len(cond) != len(embedding):
        raise ValueError(f"expected cond (N, To, D) and embedding (N, E), got {cond.shape} and {embedding.shape}")
    tiled = np.broadcast_to(embedding[:, None], (len(cond), cond.shape[1], embedding.shape[1]))
    return np.concatenate([cond, tiled], -1).astype(np.float32)


def instruction_act(policy: Any, embedding: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A rollout ActFn for instructions fixed per env (embedding (B, E)): features (n, To, D) -> chunks (n, Ta, A)."""
    return lambda cond: policy.act(with_instruction(np.asarray(cond, np.float32), embedding[:len(cond)]))

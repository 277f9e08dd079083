"""The plan-free baseline: a chunk policy (the per-skill policy's network) with the instruction as extra conditioning.

Its condition is concat(world-model features, the instruction's embedding) per observation frame,
so the same DiffusionPolicy (or GaussianPolicy) trains on every skill's demos at once and `act`
needs only the features and the embedding. The embedding is the pooled sentence embedding seen
through a frozen linear projection fit on the training phrasings (`InstructionProjection`, LDA):
the encoder puts different skills' phrasings close (cosine 0.88-0.98) and spends most of its 384
dimensions on wording, which a policy trained on 10 phrasings per skill memorises.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np


@dataclass(frozen=True)
class InstructionProjection:
    """LDA of pooled embeddings: (x - mean) @ matrix, at most S-1 dims, unit within-skill variance."""

    mean: np.ndarray  # (E,)
    matrix: np.ndarray  # (E, P)

    def __call__(self, pooled: np.ndarray) -> np.ndarray:
        """Pooled embeddings (N, E) -> projected (N, P) float32."""
        return ((np.asarray(pooled, np.float64) - self.mean) @ self.matrix).astype(np.float32)

    def state(self) -> dict[str, Any]:
        """Plain arrays for a checkpoint."""
        return {"mean": self.mean.astype(np.float32).tolist(), "matrix": self.matrix.astype(np.float32).tolist()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> InstructionProjection:
        """The inverse of `state`."""
        return cls(np.asarray(state["mean"], np.float64), np.asarray(state["matrix"], np.float64))


def fit_instruction_projection(pooled: np.ndarray, skill: np.ndarray, ridge: float = 1.0) -> InstructionProjection:
    """Fisher LDA on training phrasings (N, E) with skill labels (N,): the S-1 directions that best separate
    the skills' means against the within-skill spread, whitened within skills. N << E, so the within-skill
    scatter gets `ridge` x its mean eigenvalue on the diagonal (1.0: 95% of held-out phrasings nearest their
    skill's mean, against 82% for raw cosine nearest neighbours; 0.001: 85%)."""
    x = np.asarray(pooled, np.float64)
    labels = np.unique(skill)
    if len(labels) < 2:
        raise ValueError(f"an instruction projection needs phrasings of at least 2 skills, got {len(labels)}")
    means = np.stack([x[skill == s].mean(0) for s in labels])  # (S, E)
    within = sum(np.cov(x[skill == s].T, bias=True) for s in labels) / len(labels)  # (E, E)
    within += ridge * np.trace(within) / len(within) * np.eye(len(within)) + 1e-12 * np.eye(len(within))
    between = np.cov(means.T, bias=True)  # (E, E)
    # generalised eigenproblem between v = l within v via whitening with within^(-1/2)
    w_val, w_vec = np.linalg.eigh(within)
    white = w_vec / np.sqrt(w_val)  # (E, E): white.T @ within @ white = I
    b_val, b_vec = np.linalg.eigh(white.T @ between @ white)
    keep = np.argsort(b_val)[::-1][:len(labels) - 1]
    matrix = white @ b_vec[:, keep]  # (E, S-1): unit within-skill variance along each direction
    return InstructionProjection(x.mean(0), matrix)


def fit_on_rows(pooled: np.ndarray, rows_per_skill: Sequence[Sequence[int]]) -> InstructionProjection:
    """The LDA projection fit on pooled embeddings (M, E) of each skill's training rows (one list per skill)."""
    rows = [r for skill_rows in rows_per_skill for r in skill_rows]
    labels = np.concatenate([np.full(len(r), i) for i, r in enumerate(rows_per_skill)])
    return fit_instruction_projection(np.asarray(pooled)[rows], labels)


def with_instruction(cond: np.ndarray, embedding: np.ndarray) -> np.ndarray:
    """Features (N, To, D) and one embedding per row (N, E) -> the policy's condition (N, To, D + E)."""
    if cond.ndim != 3 or embedding.ndim != 2 or len(cond) != len(embedding):
        raise ValueError(f"expected cond (N, To, D) and embedding (N, E), got {cond.shape} and {embedding.shape}")
    tiled = np.broadcast_to(embedding[:, None], (len(cond), cond.shape[1], embedding.shape[1]))
    return np.concatenate([cond, tiled], -1).astype(np.float32)


def instruction_act(policy: Any, embedding: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A rollout ActFn for instructions fixed per env (embedding (B, E)): features (n, To, D) -> chunks (n, Ta, A)."""
    return lambda cond: policy.act(with_instruction(np.asarray(cond, np.float32), embedding[:len(cond)]))

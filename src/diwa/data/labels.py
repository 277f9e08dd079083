"""Success labels and start-state masks for frames outside a skill's demos (play), from the oracles.

A skill oracle judges a scene against the scene its episode started from. A play frame has no
episode start for the skill, so it counts as a success when the oracle says the skill would have
succeeded from one of the skill's demonstrated start scenes: "the drawer is open as far as an
expert's open_drawer ends", never a threshold written by hand on latents. A start-conditioned
classifier instead pairs a play frame with an earlier frame as its one start.
"""
from __future__ import annotations

from typing import Any

import numpy as np


def oracle_labels(skill: Any, scenes: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(T,) bool: frame t succeeds from at least one start scene; scenes (T, S), starts (N, S)."""
    unique_starts = np.unique(np.asarray(starts, dtype=np.float64), axis=0)
    labels = np.zeros(len(scenes), dtype=bool)
    for t, now in enumerate(np.asarray(scenes, dtype=np.float64)):
        labels[t] = any(skill.success(start, now) for start in unique_starts)
    return labels


def precondition_mask(skill: Any, scenes: np.ndarray, index: dict[str, int]) -> np.ndarray | None:
    """(T,) bool: frames whose scene meets the skill's reset precondition; None if the skill has none."""
    precondition = getattr(skill, "precondition", None)
    if not precondition:
        return None
    mask = np.ones(len(scenes), dtype=bool)
    for name, (low, high) in precondition.items():
        if name not in index:
            return None
        value = scenes[:, index[name]]
        mask &= (value >= low) & (value <= high)
    return mask

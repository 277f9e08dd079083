"""Imagined training frames for the classifier: the world model's prior rolled open loop with recorded actions.

The classifier is the reward in imagination, where it sees prior states, not the posterior states it
was first trained on. Replaying a real episode's actions in imagination and labelling imagined frame t
with real frame t's label teaches it what imagination looks like when the real skill succeeded, and
that imagination which has drifted into a success-like state while the real scene did not is not a
success.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np

from diwa.world_model.featurizer import Featurizer


def window_starts(length: int, window: int, stride: int) -> list[tuple[int, int]]:
    """(start, frames) of the windows of one episode: every `stride` frames, or the whole episode if shorter."""
    if length < 2:
        return []
    if length <= window:
        return [(0, length)]
    return [(s, window) for s in range(0, length - window + 1, stride)]


def imagined_frames(featurizer: Featurizer, feats: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                    labels: Sequence[np.ndarray], *, window: int, stride: int, sample: bool,
                    batch: int = 1024) -> tuple[list[np.ndarray], list[np.ndarray], list[int], list[int]]:
    """Open-loop imagined features (L-1, D), the real labels (L-1,), episode index and start frame of every window.

    feats[i] (T, D) are episode i's filtered features, actions[i] (T, A) the actions taken after each
    frame, labels[i] (T,) its per-frame success. A window starting at frame s is imagined from
    feats[i][s] with actions[i][s : s+L-1]; its imagined frame k stands for real frame s+1+k.
    """
    by_length: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for i, f in enumerate(feats):
        for s, n in window_starts(len(f), window, stride):
            by_length[n].append((i, s))
    out_feats, out_labels, out_episodes, out_starts = [], [], [], []
    for n, windows in sorted(by_length.items()):
        for lo in range(0, len(windows), batch):
            part = windows[lo: lo + batch]
            start = np.stack([feats[i][s] for i, s in part])  # (B, D)
            acts = np.stack([actions[i][s: s + n - 1] for i, s in part]).astype(np.float32)  # (B, n-1, A)
            imagined = featurizer.imagine(start, acts, sample=sample)  # (B, n-1, D)
            for (i, s), f in zip(part, imagined):
                out_feats.append(f)
                out_labels.append(np.asarray(labels[i][s + 1: s + n], dtype=bool))
                out_episodes.append(i)
                out_starts.append(s)
    return out_feats, out_labels, out_episodes, out_starts


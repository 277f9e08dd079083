"""Where imagined episodes start: the first frame of every demonstration, as world-model features and as states."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from diwa.data.hdf5 import EpisodeReader
from diwa.errors import DataError
from diwa.world_model.dynamics import stack_state


def demo_starts(latents_path: str | Path, demos_path: str | Path, state_keys: Sequence[str] | None = None, *,
                skill: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Every demo's first frame of `skill` (both files must be that skill's): its features (N, D) from the encoded
    demos and, with `state_keys`, its vector state (N, S) from the recorded demos (what the state dynamics starts
    from); None without."""
    with EpisodeReader(latents_path, kind="latents", skill=skill) as reader:
        feats = reader.array("start_features").astype(np.float32)  # (N, D)
    if not state_keys:
        return feats, None
    with EpisodeReader(demos_path, kind="demos", skill=skill, required_obs=list(state_keys)) as reader:
        states = np.stack([stack_state({k: ep.obs[k][0] for k in state_keys}, state_keys) for ep in reader])  # (N, S)
    if len(states) != len(feats):
        raise DataError(f"{demos_path} has {len(states)} demos but {latents_path} {len(feats)} start features: "
                        "re-run encode_demos")
    return feats, states.astype(np.float32)

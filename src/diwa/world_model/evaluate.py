"""Honest world-model quality: open-loop prediction error against the copy-last-observation baseline."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from diwa.data.hdf5 import Episode
from diwa.world_model.rssm import State, WorldModel


def _windows(episodes: list[Episode], length: int, count: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    valid = [i for i, e in enumerate(episodes) if e.length >= length]
    if not valid:
        raise ValueError(f"no held-out episode has {length} frames for open-loop evaluation")
    picks = rng.choice(valid, size=count)
    return [(int(i), int(rng.integers(0, episodes[i].length - length + 1))) for i in picks]


@torch.inference_mode()
def predict_open_loop(model: WorldModel, episodes: list[Episode], picks: list[tuple[int, int]], *, context: int,
                      horizon: int, device: torch.device) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Real frames (N, context + horizon, ...) of windows `picks` and the model's open-loop predictions
    (N, horizon, ...) of the frames after the context, from the recorded actions."""
    obs = {k: torch.from_numpy(np.stack([episodes[i].obs[k][s: s + context + horizon] for i, s in picks])).to(device)
           for k in model.obs_shapes}
    obs = {k: v if v.dtype == torch.uint8 else v.float() for k, v in obs.items()}
    actions = torch.from_numpy(np.stack([episodes[i].actions[s: s + context + horizon] for i, s in picks])).float().to(device)
    is_first = torch.zeros(actions.shape[:2], dtype=torch.bool, device=device)
    is_first[:, 0] = True
    context_obs = {k: v[:, :context] for k, v in obs.items()}
    post, _ = model.rssm.observe(model.embed(context_obs), actions[:, :context], is_first[:, :context], sample=False)
    last = State(post.h[:, -1], post.z[:, -1])
    # Frame context-1+k follows action context-2+k: imagine with actions from the last context frame on.
    imagined = model.rssm.imagine(last, actions[:, context - 1: context - 1 + horizon], sample=False)
    return obs, model.decode(imagined.features())


def open_loop_errors(model: WorldModel, episodes: list[Episode], *, context: int, horizons: Sequence[int],
                     windows: int, rng: np.random.Generator, device: torch.device) -> dict[str, dict[str, list[float]]]:
    """Filter `context` real frames, imagine ahead with the recorded actions, compare to the real frames.

    Vector keys: mean squared error in units of the dataset std per dimension; images: mean squared
    error of pixels in [0, 1]. Returns {key: {"model_error": [...], "copy_last_error": [...]}} per horizon.
    """
    horizon = max(horizons)
    picks = _windows(episodes, context + horizon, windows, rng)
    obs, predicted = predict_open_loop(model, episodes, picks, context=context, horizon=horizon, device=device)
    results: dict[str, dict[str, list[float]]] = {}
    for key in model.obs_shapes:
        real = obs[key][:, context: context + horizon].float()
        copy = obs[key][:, context - 1: context].float().expand_as(real)
        if key in model.normalizers:
            scale = model.normalizers[key].std
            err_model = (((predicted[key] - real) / scale) ** 2).mean(-1)  # (N, H)
            err_copy = (((copy - real) / scale) ** 2).mean(-1)
        else:
            err_model = ((predicted[key] - real) / 255.0).pow(2).mean((-3, -2, -1))
            err_copy = ((copy - real) / 255.0).pow(2).mean((-3, -2, -1))
        results[key] = {"model_error": [float(err_model[:, h - 1].mean()) for h in horizons],
                        "copy_last_error": [float(err_copy[:, h - 1].mean()) for h in horizons]}
    return results


def image_strip(model: WorldModel, episodes: list[Episode], *, key: str, context: int, horizons: Sequence[int],
                rng: np.random.Generator, device: torch.device) -> np.ndarray:
    """One held-out window as an image: real frames (top row) over imagined ones (bottom) at `horizons`."""
    horizon = max(horizons)
    picks = _windows(episodes, context + horizon, 1, rng)
    obs, predicted = predict_open_loop(model, episodes, picks, context=context, horizon=horizon, device=device)
    real = [obs[key][0, context - 1 + h].cpu().numpy() for h in horizons]
    imagined = [predicted[key][0, h - 1].round().clamp(0, 255).to(torch.uint8).cpu().numpy() for h in horizons]
    return np.concatenate([np.concatenate(real, 1), np.concatenate(imagined, 1)], 0)  # (2H, len*W, 3)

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


def _window_tensors(model: WorldModel, episodes: list[Episode], picks: list[tuple[int, int]], length: int,
                    device: torch.device) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Frames {key: (N, length, ...)} and actions (N, length, A) of windows `picks` (episode, start frame)."""
    obs = {k: torch.from_numpy(np.stack([episodes[i].obs[k][s: s + length] for i, s in picks])).to(device)
           for k in model.obs_shapes}
    obs = {k: v if v.dtype == torch.uint8 else v.float() for k, v in obs.items()}
    actions = torch.from_numpy(np.stack([episodes[i].actions[s: s + length] for i, s in picks])).float().to(device)
    return obs, actions


def _filter_from_reset(model: WorldModel, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> State:
    """Posterior states (N, T, ...) of windows filtered from their first frame, a reset (modes, no sampling)."""
    is_first = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
    is_first[:, 0] = True
    post, _ = model.rssm.observe(model.embed(obs), actions, is_first, sample=False)
    return post


@torch.inference_mode()
def _filter_context(model: WorldModel, episodes: list[Episode], picks: list[tuple[int, int]], *, context: int,
                    horizon: int, device: torch.device) -> tuple[dict[str, torch.Tensor], State, torch.Tensor]:
    """Real frames (N, context + horizon, ...) of windows `picks`, the posterior at the last context frame,
    and the recorded actions (N, horizon, A) that follow it."""
    obs, actions = _window_tensors(model, episodes, picks, context + horizon, device)
    post = _filter_from_reset(model, {k: v[:, :context] for k, v in obs.items()}, actions[:, :context])
    # Frame context-1+k follows action context-2+k: imagine with actions from the last context frame on.
    return obs, State(post.h[:, -1], post.z[:, -1]), actions[:, context - 1: context - 1 + horizon]


@torch.inference_mode()
def _forecast(model: WorldModel, last: State, future: torch.Tensor, samples: int) -> dict[str, torch.Tensor]:
    """Decoded open-loop predictions (N, H, ...) from `last` with actions `future` (N, H, A); see predict_open_loop."""
    if samples == 0:
        return model.decode(model.rssm.imagine(last, future, sample=False).features())
    n = len(future)
    tiled = State(last.h.repeat(samples, 1), last.z.repeat(samples, 1))  # (samples*N, ...)
    decoded = model.decode(model.rssm.imagine(tiled, future.repeat(samples, 1, 1), sample=True).features())
    return {k: v.view(samples, n, *v.shape[1:]).mean(0) for k, v in decoded.items()}


def predict_open_loop(model: WorldModel, episodes: list[Episode], picks: list[tuple[int, int]], *, context: int,
                      horizon: int, device: torch.device,
                      samples: int = 0) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Real frames (N, context + horizon, ...) of windows `picks` and the model's open-loop predictions
    (N, horizon, ...) of the frames after the context, from the recorded actions.

    samples 0: one rollout through the prior's modes; samples n: the mean of n decoded rollouts that
    sample the prior's latents (the model's point forecast; n = 1 is one imagined future).
    """
    obs, last, future = _filter_context(model, episodes, picks, context=context, horizon=horizon, device=device)
    return obs, _forecast(model, last, future, samples)


def _errors(model: WorldModel, key: str, predicted: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """(N, H) squared error: per-dim std units for vectors, pixels in [0, 1] for images."""
    if key in model.normalizers:
        return (((predicted - real) / model.normalizers[key].std) ** 2).mean(-1)
    return ((predicted - real) / 255.0).pow(2).mean((-3, -2, -1))


def open_loop_errors(model: WorldModel, episodes: list[Episode], *, context: int, horizons: Sequence[int],
                     windows: int, rng: np.random.Generator, device: torch.device,
                     samples: int = 8) -> dict[str, dict[str, list[float]]]:
    """Filter `context` real frames, imagine ahead with the recorded actions, compare to the real frames.

    Vector keys: mean squared error in units of the dataset std per dimension; images: mean squared
    error of pixels in [0, 1]. Per key and horizon: `model_error` of the model's point forecast (the
    mean of `samples` sampled futures), `sample_error` of one sampled future (what imagination
    sees), `mode_error` of the rollout through the prior's modes, and `copy_last_error`.
    """
    horizon = max(horizons)
    picks = _windows(episodes, context + horizon, windows, rng)
    obs, last, future = _filter_context(model, episodes, picks, context=context, horizon=horizon, device=device)
    predictions = {name: _forecast(model, last, future, n)  # one filter of the context, three forecasts from it
                   for name, n in (("model_error", samples), ("sample_error", 1), ("mode_error", 0))}
    results: dict[str, dict[str, list[float]]] = {}
    for key in model.obs_shapes:
        real = obs[key][:, context: context + horizon].float()
        copy = obs[key][:, context - 1: context].float().expand_as(real)
        errors = {name: _errors(model, key, pred[key], real) for name, pred in predictions.items()}
        errors["copy_last_error"] = _errors(model, key, copy, real)
        results[key] = {name: [float(err[:, h - 1].mean()) for h in horizons] for name, err in errors.items()}
    return results


@torch.inference_mode()
def filtering_errors(model: WorldModel, episodes: list[Episode], *,
                     device: torch.device) -> dict[str, dict[str, float]]:
    """Posterior reconstruction error per key on whole episodes: at the first frame, and over the later frames.

    Imagination starts from the filtered first frame of a demo or an evaluation episode, so its
    detail bounds what imagination can know about the start (units as in open_loop_errors).
    """
    sums: dict[str, list[float]] = {k: [0.0, 0.0] for k in model.obs_shapes}
    later_frames = 0
    for episode in episodes:  # whole episodes, one at a time (lengths may differ)
        obs, actions = _window_tensors(model, [episode], [(0, 0)], episode.length, device)  # (1, T, ...)
        decoded = model.decode(_filter_from_reset(model, obs, actions).features())
        for key in model.obs_shapes:
            err = _errors(model, key, decoded[key].float(), obs[key].float())[0]  # (T,)
            sums[key][0] += float(err[0])
            sums[key][1] += float(err[1:].sum())
        later_frames += episode.length - 1
    return {k: {"first_frame": first / len(episodes), "later_frames": later / max(later_frames, 1)}
            for k, (first, later) in sums.items()}


def image_strip(model: WorldModel, episodes: list[Episode], *, key: str, context: int, horizons: Sequence[int],
                rng: np.random.Generator, device: torch.device) -> np.ndarray:
    """One held-out window as an image: real frames (top row) over one imagined future (bottom) at `horizons`."""
    horizon = max(horizons)
    picks = _windows(episodes, context + horizon, 1, rng)
    obs, predicted = predict_open_loop(model, episodes, picks, context=context, horizon=horizon, device=device,
                                       samples=1)
    real = [obs[key][0, context - 1 + h].cpu().numpy() for h in horizons]
    imagined = [predicted[key][0, h - 1].round().clamp(0, 255).to(torch.uint8).cpu().numpy() for h in horizons]
    return np.concatenate([np.concatenate(real, 1), np.concatenate(imagined, 1)], 0)  # (2H, len*W, 3)

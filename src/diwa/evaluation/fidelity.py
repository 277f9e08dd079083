"""The fidelity gate's measures: does imagination agree with the simulator on real episodes, before any fine-tuning?

Three views, cheapest first:

- `chunk_fidelity` (state dynamics) and `prior_chunk_fidelity` (the RSSM prior): every executed chunk of
  real episodes predicted from its real first state, so no error compounds: the end-effector error at the
  chunk's end in free space and at contact, and per scene variable whether it changed (an *event*: |change| above its event size) for real, in the
  prediction, or both. A model that invents presses has many imagined-only events.
- replayed outcomes (`imagination_calibration` of replays, in the stage): each real episode's actions
  open loop in imagination, P(imagined success | real success) and P(imagined success | real failure).
- `ordering`: policies ranked by imagined and by real success; a model fine-tuning can trust ranks them
  as reality does.
"""
from __future__ import annotations

import itertools
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from diwa.evaluation.rollout import EvalResult
from diwa.evaluation.stats import imagination_calibration
from diwa.imagination.base import RewardFn, filtered_successes
from diwa.world_model.dynamics import chunk_windows
from diwa.world_model.rssm import WorldModel


@torch.no_grad()
def chunk_fidelity(dynamics: Any, states: Sequence[np.ndarray], actions: Sequence[np.ndarray], *, position: slice,
                   scene: slice, event_size: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """One chunk ahead from every executed chunk's real first state (states (L+1, S), actions (L, A) per episode).

    `position` is the end effector's xyz in the state (metres), `scene` the scene variables `names` with
    `event_size` (K,) each: a chunk is at contact when some scene variable changes by more than its size.
    Returns the chunk counts, the EE error (cm) at the chunk's end in free space and at contact, and per
    variable the events seen for real, in the prediction, in both.
    """
    first, acts, frames = chunk_windows(states, actions, dynamics.chunk, stride=dynamics.chunk)  # executed chunks
    if len(first) == 0:
        raise ValueError(f"no episode has a whole chunk of {dynamics.chunk} actions")
    device = next(dynamics.parameters()).device
    predicted = dynamics(first.to(device), acts.to(device))[:, -1].cpu().numpy()  # (N, S) an ensemble's mean
    first, end = first.numpy(), frames[:, -1].numpy()  # (N, S) before and after each chunk
    return _chunk_scores(first[:, position], end[:, position], predicted[:, position], first[:, scene],
                         end[:, scene], predicted[:, scene], event_size, names)


@torch.no_grad()
def prior_chunk_fidelity(model: WorldModel, features: Sequence[np.ndarray],
                         observations: Sequence[Mapping[str, np.ndarray]], actions: Sequence[np.ndarray], *, chunk: int, position_key: str, scene_key: str,
                         event_size: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """chunk_fidelity of the RSSM prior: each executed chunk imagined from its real first frame's posterior
    features (L+1, D per episode), the end effector read from the frame decoded at the chunk's end.

    `observations` hold each episode's real `position_key` (first 3 dims: xyz) and `scene_key` (L+1, d); the scene
    says which chunks are at contact. Imagined events are counted only when the world model decodes the scene
    (a vision model does not: its event fields are None).
    """
    if position_key not in model.vector_keys:
        raise ValueError(f"the world model decodes {model.vector_keys}, not the end effector's {position_key!r}")
    real = [np.concatenate([o[position_key][:, :3], o[scene_key]], 1) for o in observations]  # (L+1, 3 + K)
    start_feats, acts, _ = chunk_windows(features, actions, chunk, stride=chunk)  # (N, D), (N, Ta, A)
    first, _, frames = chunk_windows(real, actions, chunk, stride=chunk)  # (N, 3 + K), (N, Ta, 3 + K)
    if len(first) == 0:
        raise ValueError(f"no episode has a whole chunk of {chunk} actions")
    device = next(model.parameters()).device
    rssm = model.rssm
    # the latents' modes, as imagination runs; the chunk's last frame is decoded
    end_feats = rssm.imagine(rssm.split_features(start_feats.to(device)), acts.to(device), sample=False).features()
    decoded = model.decode(end_feats[:, -1])  # (N, D) -> key -> (N, d)
    predicted_pos = decoded[position_key][:, :3].cpu().numpy()  # (N, 3)
    predicted_scene = decoded[scene_key].cpu().numpy() if scene_key in decoded else None  # (N, K) or None
    first, end = first.numpy(), frames[:, -1].numpy()
    return _chunk_scores(first[:, :3], end[:, :3], predicted_pos, first[:, 3:], end[:, 3:], predicted_scene,
                         event_size, names)


def _chunk_scores(first_pos: np.ndarray, end_pos: np.ndarray, predicted_pos: np.ndarray, first_scene: np.ndarray,
                  end_scene: np.ndarray, predicted_scene: np.ndarray | None, event_size: np.ndarray,
                  names: Sequence[str]) -> dict[str, Any]:
    """chunk_fidelity's measures from positions (N, 3) and scenes (N, K) before, after and predicted (None: the
    model predicts no scene, so no imagined events)."""
    size = np.asarray(event_size, dtype=np.float64)
    real_event = np.abs(end_scene - first_scene) > size  # (N, K)
    contact = real_event.any(1)  # (N,)
    error_cm = 100 * np.linalg.norm(predicted_pos - end_pos, axis=1)  # (N,)
    out: dict[str, Any] = {"chunks": len(first_pos), "contact_chunks": int(contact.sum()),
                           "ee_error_free_cm": _mean(error_cm[~contact]),
                           "ee_error_contact_cm": _mean(error_cm[contact]),
                           "event_recall": None, "event_precision": None, "false_events_per_100_chunks": None,
                           "events": {name: {"real": int(real_event[:, k].sum()), "imagined": None, "both": None}
                                      for k, name in enumerate(names)}}
    if predicted_scene is None:
        return out
    imagined_event = np.abs(predicted_scene - first_scene) > size  # (N, K)
    for k, name in enumerate(names):
        out["events"][name].update(imagined=int(imagined_event[:, k].sum()),
                                   both=int((real_event[:, k] & imagined_event[:, k]).sum()))
    real_n, im_n = int(real_event.sum()), int(imagined_event.sum())
    both_n = int((real_event & imagined_event).sum())
    out["event_recall"] = both_n / real_n if real_n else None  # real events the model also predicts
    out["event_precision"] = both_n / im_n if im_n else None  # predicted events that really happen
    out["false_events_per_100_chunks"] = 100 * (im_n - both_n) / len(first_pos)
    return out


def reward_on_real_frames(reward_fn: RewardFn, result: EvalResult, *, execute: int, success_threshold: float,
                          success_frames: int, device: Any) -> dict[str, float | None]:
    """imagination_calibration of the success rule on each real episode's own filtered frames (the dynamics taken
    out): how often the reward fires on real failures (`filtered`)."""
    fired = filtered_successes(reward_fn, [torch.from_numpy(f).to(device) for f in result.features], execute=execute,
                               success_threshold=success_threshold, success_frames=success_frames)  # (N,)
    return imagination_calibration(result.successes, fired.cpu().numpy()[None])


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if len(x) else None


def ordering(real: Mapping[str, float], imagined: Mapping[str, float]) -> dict[str, Any]:
    """Policies' real and imagined success rates (name -> rate): the pairs imagination orders as reality does (a tie
    on either side counts as disagreement), and whether imagination's best is a real best."""
    if set(real) != set(imagined) or len(real) < 2:
        raise ValueError(f"need the same >= 2 policies on both sides, got {sorted(real)} and {sorted(imagined)}")
    pairs = list(itertools.combinations(sorted(real), 2))
    agree = sum((real[a] - real[b]) * (imagined[a] - imagined[b]) > 0 for a, b in pairs)
    chosen = max(sorted(imagined), key=lambda n: imagined[n])
    return {"pairs": len(pairs), "pairs_agree": int(agree), "imagined_pick": chosen,
            "pick_is_real_best": bool(real[chosen] == max(real.values()))}

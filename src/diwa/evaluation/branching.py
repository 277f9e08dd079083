"""Does imagination see what a different action does? Branch a real episode and its imagination at every decision.

At each decision of a real episode the policy's chunk (branch A) and the same chunk with Gaussian noise
(branch B) are both executed from the very same state, then followed by a few more chunks of the
policy with the same sampling noise in both branches. For real, the simulator's state is restored
between the branches; in imagination both branches start from the posterior features at the decision
and roll the prior. Fine-tuning needs imagination to tell the branches apart where reality does:
the real and imagined divergences of the two branches should correlate, and a perturbation that flips
the real outcome should flip the imagined reward too. The episode itself goes on with branch A's chunk.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from diwa.world_model.featurizer import Featurizer

ChunkFn = Callable[[torch.Tensor], torch.Tensor]  # condition (B, To, D) -> action chunk (B, Ta, A)
RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (feats (B, D), episode starts (B, D)) -> P


@dataclass
class Branches:
    """Per decision point: how far the two branches' last frames are apart, real and imagined, and their outcomes."""

    real: dict[str, np.ndarray]  # obs key -> (P,) L2 distance between branch A's and B's last real frames
    imagined: dict[str, np.ndarray]  # obs key -> (P,) the same between their last decoded imagined frames
    real_success: np.ndarray  # (P, 2) the oracle fired in branch A / B
    imagined_success: np.ndarray  # (P, 2) the reward fired at a chunk end of imagined branch A / B


def _sim(env: Any) -> Any:
    """The env under its wrappers: where get_state / set_state live."""
    return getattr(env, "unwrapped", env)


def supports_branching(env: Any) -> bool:
    """True when the env can save and restore its full simulator state (get_state / set_state)."""
    return callable(getattr(_sim(env), "get_state", None)) and callable(getattr(_sim(env), "set_state", None))


def _frame(featurizer: Featurizer, obs: dict) -> dict[str, np.ndarray]:
    """One env's observation as the featurizer's batch of one: {key: (1, ...)}."""
    return {k: np.asarray(obs[k])[None] for k in featurizer.model.obs_shapes}


def _chunk(act_batch: ChunkFn, history: list[torch.Tensor], obs_horizon: int, execute: int, seed: int,
           device: torch.device) -> np.ndarray:
    """The policy's chunk for one env from its last obs_horizon features, sampled with a fixed seed."""
    torch.manual_seed(seed)
    cond = torch.stack(history[-obs_horizon:], 0)[None].to(device)  # (1, To, D)
    return act_batch(cond)[0, :execute].detach().cpu().numpy().astype(np.float32)  # (Ta, A)


@dataclass
class _Real:
    """Where a real episode stands: the filter's state, the features so far, the last observation, success so far."""

    state: Any
    history: list[torch.Tensor]
    obs: dict
    success: bool = False


def _step_chunk(env: Any, featurizer: Featurizer, at: _Real, actions: np.ndarray) -> _Real:
    """Execute `actions` (Ta, A) for real from `at`, filtering every frame; a new _Real (`at` is left as it was)."""
    state, history, obs, success = at.state, list(at.history), at.obs, at.success
    for action in actions:
        obs, _, _, _, info = env.step(action)
        success |= bool(info.get("success", False))
        state, feats = featurizer.step(state, _frame(featurizer, obs), action[None], np.zeros(1, dtype=bool))
        history.append(torch.as_tensor(feats[0]))
    return _Real(state, history, obs, success)


def _imagined_branch(featurizer: Featurizer, reward_fn: RewardFn, history: list[torch.Tensor], start: torch.Tensor,
                     first: np.ndarray, follow: Callable[[list[torch.Tensor], int], np.ndarray], chunks: int,
                     threshold: float, sample: bool) -> tuple[dict[str, np.ndarray], bool]:
    """A branch in the prior from the decision's features: the last decoded frame and whether the reward fired."""
    history, success = list(history), False
    for c in range(chunks + 1):
        actions = first if c == 0 else follow(history, c)
        frames = featurizer.imagine(history[-1].numpy()[None], actions[None], sample=sample)[0]  # (Ta, D)
        history.extend(torch.as_tensor(f) for f in frames)
        p = reward_fn(torch.as_tensor(frames[-1:]).to(featurizer.device), start[None].to(featurizer.device))
        success |= bool(p.item() > threshold)
    return {k: v[0] for k, v in featurizer.decode(history[-1].numpy()[None]).items()}, success


def branch_episodes(env: Any, act_batch: ChunkFn, featurizer: Featurizer, reward_fn: RewardFn, *, skill: str,
                    start_seeds: Sequence[int], noise: float, follow_chunks: int, max_steps: int, execute: int,
                    obs_horizon: int, success_threshold: float = 0.5, sample_latents: bool = False,
                    seed: int = 0) -> Branches:
    """Branch every decision of one real episode per start seed (one env; its state is saved and restored)."""
    if not supports_branching(env):
        raise TypeError(f"{type(env).__name__} has no get_state / set_state: the branch check needs to restore states")
    sim = _sim(env)
    keys = [k for k, shape in featurizer.model.obs_shapes.items() if len(shape) == 1]  # vector observations
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(seed)
    real: dict[str, list[float]] = {k: [] for k in keys}
    imagined: dict[str, list[float]] = {k: [] for k in keys}
    real_success, imagined_success = [], []
    for episode, start_seed in enumerate(start_seeds):
        obs, _ = env.reset(seed=int(start_seed), options={"skill": skill})
        state, feats = featurizer.step(featurizer.initial(1), _frame(featurizer, obs),
                                       np.zeros((1, env.action_space.shape[0]), np.float32), np.ones(1, dtype=bool))
        start = torch.as_tensor(feats[0])
        at = _Real(state, [start] * obs_horizon, obs)  # padded by repeating the first frame, as in evaluation
        for decision in range(-(-max_steps // execute)):
            base_seed = seed + 100_003 * episode + 101 * decision

            def follow(h: list[torch.Tensor], c: int, base_seed: int = base_seed) -> np.ndarray:
                # the same sampling noise in both branches
                return _chunk(act_batch, h, obs_horizon, execute, base_seed + c, featurizer.device)

            chunk = follow(at.history, 0)
            noisy = np.clip(chunk + noise * rng.standard_normal(chunk.shape), low, high).astype(np.float32)
            saved = sim.get_state()
            ends, outcomes = [], []
            for first in (chunk, noisy):
                sim.set_state(saved)
                now = _step_chunk(env, featurizer, _Real(at.state, at.history, at.obs), first)
                if first is chunk:  # the episode goes on from here, with the policy's own chunk
                    resume, after_chunk = sim.get_state(), now
                for c in range(1, follow_chunks + 1):
                    now = _step_chunk(env, featurizer, now, follow(now.history, c))
                ends.append(now.obs)
                outcomes.append(now.success)
            dreams = [_imagined_branch(featurizer, reward_fn, at.history, start, first, follow, follow_chunks,
                                       success_threshold, sample_latents) for first in (chunk, noisy)]
            for k in keys:
                real[k].append(float(np.linalg.norm(np.asarray(ends[0][k]) - np.asarray(ends[1][k]))))
                imagined[k].append(float(np.linalg.norm(dreams[0][0][k] - dreams[1][0][k])))
            real_success.append(outcomes)
            imagined_success.append([dreams[0][1], dreams[1][1]])
            sim.set_state(resume)
            at = after_chunk
            if at.success:
                break
    return Branches({k: np.array(v) for k, v in real.items()}, {k: np.array(v) for k, v in imagined.items()},
                    np.array(real_success, dtype=bool).reshape(-1, 2),
                    np.array(imagined_success, dtype=bool).reshape(-1, 2))


def branch_summary(branches: Branches) -> dict[str, Any]:
    """Mean divergences real / imagined and their correlation per obs key; how often imagination flips with reality."""
    def correlation(x: np.ndarray, y: np.ndarray) -> float | None:
        return float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else None

    real_flip = branches.real_success[:, 0] != branches.real_success[:, 1]  # (P,)
    imagined_flip = branches.imagined_success[:, 0] != branches.imagined_success[:, 1]
    return {
        "points": int(len(real_flip)),
        "by_key": {k: {"real": float(branches.real[k].mean()), "imagined": float(branches.imagined[k].mean()),
                       "correlation": correlation(branches.real[k], branches.imagined[k])}
                   for k in branches.real if len(branches.real[k])},
        "real_flips": int(real_flip.sum()),
        "imagined_flip_given_real_flip": float(imagined_flip[real_flip].mean()) if real_flip.any() else None,
        "imagined_flip_given_no_real_flip": float(imagined_flip[~real_flip].mean()) if (~real_flip).any() else None,
    }

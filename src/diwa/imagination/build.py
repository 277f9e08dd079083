"""The one place an imagination is put together from params: its dynamics, its reward and its success rule.

fine-tuning (its envs), evaluation (imagined beside real success) and the probes in bench/ all build
theirs here, so what they imagine in is the same by construction.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from diwa.config import ImaginationConfig
from diwa.errors import ConfigError
from diwa.imagination.base import ChunkFn, ImaginedEnv, RewardFn
from diwa.imagination.prior import DreamEnv, imagined_successes, replayed_successes
from diwa.imagination.state import StateDreamEnv, StateRewardFn, state_imagined_successes
from diwa.imagination.support import SuccessSupport
from diwa.world_model.dynamics import ChunkDynamics, DynamicsEnsemble, load_dynamics, state_slices
from diwa.world_model.rssm import WorldModel

Oracle = Callable[[np.ndarray, np.ndarray], bool]  # a skill's success: (start scene (S,), scene now (S,)) -> bool


def build_reward(kind: str, model: WorldModel, success: Oracle, classifier_path: str, device: Any,
                 oracle_keys: Sequence[str] = ("scene",)) -> RewardFn:
    """P(success) of features (B, D) from starts (B, D): the skill's latent classifier, or (kind decoded_oracle)
    the skill's oracle on the decoded `oracle_keys` (the env spec's), a privileged ablation."""
    if kind == "decoded_oracle":
        from diwa.reward.oracle import DecodedSceneOracle

        return DecodedSceneOracle(model, success, oracle_keys).probability
    from diwa.reward import classifier_reward, load_classifier

    classifier, _ = load_classifier(classifier_path, device, made_by="train_classifier")
    return classifier_reward(classifier.requires_grad_(False), model)


@dataclass
class Imagination:
    """A skill's imagination: the world model, what steps it (state dynamics, or None: the RSSM's prior), the reward
    (on features, or on imagined states) and the success rule fine-tuning and evaluation share."""

    model: WorldModel
    dynamics: ChunkDynamics | DynamicsEnsemble | None
    obs_keys: tuple[str, ...]
    reward_fn: RewardFn | None
    state_reward: StateRewardFn | None
    success_threshold: float
    success_frames: int
    support: SuccessSupport | None = None  # successes count only near real ones (state dynamics only)

    @property
    def state_keys(self) -> list[str] | None:
        """The obs keys an imagined state stacks (state dynamics), or None (the RSSM prior has no state)."""
        return list(self.obs_keys) if self.dynamics is not None else None

    def _state_kwargs(self) -> dict:
        return dict(model=self.model, dynamics=self.dynamics, obs_keys=self.obs_keys, reward_fn=self.reward_fn,
                    state_reward=self.state_reward, success_threshold=self.success_threshold,
                    support=self.support)

    def env(self, start_feats: torch.Tensor, start_states: torch.Tensor | None, *, num_envs: int,
            max_episode_steps: int, obs_horizon: int = 1, generator: torch.Generator | None = None) -> ImaginedEnv:
        """`num_envs` auto-resetting imagined episodes from random starts: features (N, D) and states (N, S)."""
        if self.dynamics is None:
            return DreamEnv(self.model, self.reward_fn, start_feats, num_envs=num_envs,
                            max_episode_steps=max_episode_steps, obs_horizon=obs_horizon,
                            success_threshold=self.success_threshold, success_frames=self.success_frames,
                            generator=generator)
        return StateDreamEnv(start_feats=start_feats, start_states=start_states, num_envs=num_envs,
                             max_episode_steps=max_episode_steps, obs_horizon=obs_horizon, generator=generator,
                             **self._state_kwargs())

    @torch.no_grad()
    def successes(self, act: ChunkFn | None, start_feats: torch.Tensor, start_states: torch.Tensor | None, *,
                  repeats: int, max_episode_steps: int, execute: int, obs_horizon: int = 1,
                  replay: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Imagined outcomes (repeats, N) from each start (features (N, D), states (N, S)): of the policy `act`,
        or with act None of replaying each episode's actions (L_i, A) in `replay`."""
        if self.dynamics is not None:
            return state_imagined_successes(self._state_kwargs(), act, start_feats, start_states, repeats=repeats,
                                            max_episode_steps=max_episode_steps, execute=execute,
                                            obs_horizon=obs_horizon, replay=replay)
        rule = dict(repeats=repeats, max_episode_steps=max_episode_steps, execute=execute,
                    success_threshold=self.success_threshold, success_frames=self.success_frames)
        if act is None:
            return replayed_successes(self.model, self.reward_fn, start_feats, replay, **rule)
        return imagined_successes(self.model, self.reward_fn, act, start_feats, obs_horizon=obs_horizon, **rule)


def build_imagination(cfg: ImaginationConfig, model: WorldModel, *, success: Oracle, classifier_path: str,
                      dynamics_path: str, execute: int, obs_horizon: int, device: Any,
                      success_positions: np.ndarray | None = None,
                      oracle_keys: Sequence[str] = ("scene",)) -> Imagination:
    """The imagination params' `imagination` section asks for, checked against the world model and the policy;
    `success_positions` (M, 3): where the skill's real successes had the end effector (imagination.support_radius);
    `oracle_keys`: the observation keys the skill's oracle reads (the env spec's)."""
    reward_fn = build_reward(cfg.reward, model, success, classifier_path, device, oracle_keys)
    if cfg.dynamics == "rssm":
        return Imagination(model, None, tuple(model.obs_shapes), reward_fn, None, cfg.success_threshold,
                           cfg.success_frames)
    if cfg.success_frames != 1:
        raise ConfigError(f"imagination.dynamics: state supports imagination.success_frames 1 (got "
                          f"{cfg.success_frames}); use imagination.dynamics=rssm")
    dynamics, keys = load_dynamics(dynamics_path, device, made_by="train_dynamics")
    if set(keys) != set(model.obs_shapes):
        raise ConfigError(f"{dynamics_path} models {keys}, the world model filters {list(model.obs_shapes)}: "
                          "set dynamics.keys to the world model's obs_keys")
    if dynamics.chunk != execute:
        raise ConfigError(f"{dynamics_path} predicts chunks of {dynamics.chunk} actions, the policy executes "
                          f"{execute}: re-run train_dynamics")
    slices = state_slices({k: model.obs_shapes[k][0] for k in keys}, keys)
    state_reward = None
    if cfg.reward == "decoded_oracle":  # the oracle on the imagined state's own scene (no decoder needed)
        missing = [k for k in oracle_keys if k not in keys]
        if missing:
            raise ConfigError(f"imagination.reward decoded_oracle with state dynamics needs the oracle's "
                              f"{', '.join(map(repr, missing))} in dynamics.keys")
        from diwa.reward.oracle import StateSceneOracle

        state_reward, reward_fn = StateSceneOracle(success, [slices[k] for k in oracle_keys]).probability, None
    support = None
    if cfg.support_radius is not None:
        if cfg.support_key not in keys:
            raise ConfigError(f"imagination.support_key {cfg.support_key!r} is not in the dynamics' state {keys}")
        if success_positions is None or len(success_positions) == 0:
            raise ConfigError("imagination.support_radius: no real success positions given (the skill's demos)")
        at = slices[cfg.support_key].start
        support = SuccessSupport(success_positions, cfg.support_radius, slice(at, at + 3))
    return Imagination(model, dynamics, tuple(keys), reward_fn, state_reward, cfg.success_threshold,
                       cfg.success_frames, support)

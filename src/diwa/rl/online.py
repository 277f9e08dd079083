"""The online DPPO baseline's environment: real PlayTable envs behind the DreamEnv interface.

The same PPO loop (`diwa.rl.finetune.finetune`) runs against this batch of simulators instead of
the world model: the policy still sees the world model's filtered features of the real
observations (as in evaluation), the reward is the oracle's success, and every env step is
counted. Starts come from their own seed stream, never from the evaluation starts. The simulators
run on the CPU; what a step returns is on the world model's device, where the PPO's tensors are.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from diwa.imagination.base import DreamStep
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.rssm import State


class RealEnvBatch:
    """`len(envs)` simulators stepped in lockstep; `step(chunk)` executes a chunk, auto-resets finished ones."""

    def __init__(self, envs: Sequence[Any], featurizer: Featurizer, *, skill: str, max_episode_steps: int,
                 obs_horizon: int = 1, seed: int = 0) -> None:
        self.envs, self.featurizer, self.skill = list(envs), featurizer, skill
        self.num_envs, self.max_episode_steps, self.obs_horizon = len(envs), max_episode_steps, obs_horizon
        self.keys = list(featurizer.model.obs_shapes)
        self.action_dim = self.envs[0].action_space.shape[0]
        self.seeds = np.random.SeedSequence(seed)
        self.env_steps = 0
        self.elapsed = np.zeros(self.num_envs, dtype=int)
        self.state = featurizer.initial(self.num_envs)
        self.device = featurizer.device  # the condition and every DreamStep tensor: where the PPO runs
        self.history = torch.zeros(self.num_envs, obs_horizon, featurizer.feat_dim, device=self.device)  # (B, To, D)
        self._obs: list[dict[str, np.ndarray]] = [{} for _ in self.envs]

    def _new_seed(self) -> int:
        return int(self.seeds.spawn(1)[0].generate_state(1)[0])

    def _filter(self, actions: np.ndarray) -> torch.Tensor:
        """Filter every env's latest frame after `actions` (B, A); returns features (B, D)."""
        obs = {k: np.stack([o[k] for o in self._obs]) for k in self.keys}
        self.state, feats = self.featurizer.step(self.state, obs, actions, np.zeros(self.num_envs, dtype=bool))
        return torch.from_numpy(feats).to(self.device)

    def _start_episodes(self, which: np.ndarray) -> None:
        """Reset envs `which` (B,) bool to fresh seeded starts and filter their first frames; the others keep
        their model state."""
        idx = np.flatnonzero(which)
        for i in idx:
            self._obs[i], _ = self.envs[i].reset(seed=self._new_seed(), options={"skill": self.skill})
            self.elapsed[i] = 0
        obs = {k: np.stack([self._obs[i][k] for i in idx]) for k in self.keys}
        post, feats = self.featurizer.step(self.featurizer.initial(len(idx)), obs,
                                           np.zeros((len(idx), self.action_dim), np.float32),
                                           np.ones(len(idx), dtype=bool))
        rows = torch.from_numpy(idx).to(self.state.h.device)
        h, z = self.state.h.clone(), self.state.z.clone()
        h[rows], z[rows] = post.h, post.z
        self.state = State(h, z)
        self.history[rows] = torch.from_numpy(feats).to(self.device)[:, None].repeat(1, self.obs_horizon, 1)

    def reset(self, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every env to a fresh seeded start; returns the policy's condition (B, To, D)."""
        if starts is not None:
            raise ValueError("real envs start from their own seeded resets, not from given start states")
        self._start_episodes(np.ones(self.num_envs, dtype=bool))
        return self.history.clone()

    def step(self, chunk: torch.Tensor) -> DreamStep:
        """Execute actions (B, Te, A) in the simulators; success (oracle) at any step ends the episode."""
        actions = chunk.detach().cpu().numpy().astype(np.float32)
        success = np.zeros(self.num_envs, dtype=bool)
        active = np.ones(self.num_envs, dtype=bool)
        for j in range(actions.shape[1]):
            for i, env in enumerate(self.envs):
                if not active[i]:
                    continue
                self._obs[i], _, _, _, info = env.step(actions[i, j])
                self.env_steps += 1
                self.elapsed[i] += 1
                if info.get("success", False):
                    success[i], active[i] = True, False
                elif self.elapsed[i] >= self.max_episode_steps:
                    active[i] = False
            feats = self._filter(actions[:, j])
            self.history = torch.cat([self.history[:, 1:], feats[:, None]], 1)
            if not active.any():
                break
        final_obs = self.history.clone()
        truncated = ~success & (self.elapsed >= self.max_episode_steps)
        ends = success | truncated
        if ends.any():
            self._start_episodes(ends)
        succeeded = torch.from_numpy(success).to(self.device)
        return DreamStep(obs=self.history.clone(), final_obs=final_obs, reward=succeeded.float(),
                         success_prob=succeeded.float(), terminated=succeeded,
                         truncated=torch.from_numpy(truncated).to(self.device))

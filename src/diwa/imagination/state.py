"""Imagination in the state dynamics model (ChunkDynamics), its frames filtered by the RSSM's posterior (the default).

Like the prior's DreamEnv, nothing here touches a simulator. Each env carries the imagined low-dimensional state
(proprio, scene) and the RSSM's filter state: a chunk is predicted frame by frame by the dynamics
model, every predicted frame is filtered by the RSSM's posterior as a real frame would be, and the
policy is conditioned on those features. A DynamicsEnsemble predicts each env's chunk with a member drawn
at random for that chunk. The reward reads either the features (the classifier)
or the imagined state itself (`state_reward`, e.g. the skill's oracle on the imagined scene).
"""
from __future__ import annotations

from typing import Callable

import torch

from diwa.imagination.base import ChunkFn, DreamStep, RewardFn, imagine_episodes, replay_chunks
from diwa.world_model.dynamics import ChunkDynamics, DynamicsEnsemble, state_slices
from diwa.world_model.rssm import WorldModel

StateRewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # states (B, S), start states (B, S) -> P (B,)


class StateDreamEnv:
    """`num_envs` imagined episodes from paired start (features (N, D), states (N, S)); one step executes a chunk."""

    def __init__(self, model: WorldModel, dynamics: ChunkDynamics | DynamicsEnsemble, start_feats: torch.Tensor,
                 start_states: torch.Tensor, *, num_envs: int, max_episode_steps: int,
                 reward_fn: RewardFn | None = None, state_reward: StateRewardFn | None = None,
                 obs_keys: tuple[str, ...] = ("proprio", "scene"), success_threshold: float = 0.5,
                 support: Callable[[torch.Tensor], torch.Tensor] | None = None, obs_horizon: int = 1,
                 generator: torch.Generator | None = None) -> None:
        if (reward_fn is None) == (state_reward is None):
            raise ValueError("give exactly one of reward_fn (on features) and state_reward (on imagined states)")
        if len(start_feats) != len(start_states) or len(start_feats) == 0:
            raise ValueError(f"start features ({len(start_feats)}) and states ({len(start_states)}) must pair up "
                             "(N >= 1)")
        self.model, self.dynamics = model.eval(), dynamics.eval()
        self.reward_fn, self.state_reward = reward_fn, state_reward
        self.start_feats, self.start_states = start_feats, start_states
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.success_threshold, self.generator = success_threshold, generator
        self.support = support  # states (B, S) -> (B,) bool: may a success be paid here (SuccessSupport)
        if obs_horizon < 1:
            raise ValueError(f"obs_horizon must be >= 1, got {obs_horizon}")
        self.obs_horizon = obs_horizon  # the policy's condition: the last To filtered frames' features
        self.device = start_feats.device
        self.slices = state_slices({k: model.obs_shapes[k][0] for k in obs_keys}, obs_keys)
        self.elapsed = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._assign(torch.zeros(num_envs, dtype=torch.long, device=self.device))

    def _assign(self, idx: torch.Tensor, where: torch.Tensor | None = None) -> None:
        """Put start `idx` (E,) into envs `where` (E,) bool mask (all envs when None)."""
        if where is None:
            self.states = self.start_states[idx].clone()  # (B, S) imagined state
            self.feats = self.start_feats[idx].clone()  # (B, D) the RSSM filter's state, concat(h, z)
            self.episode_feats, self.episode_states = self.feats.clone(), self.states.clone()
            self.history = self.feats[:, None].repeat(1, self.obs_horizon, 1)  # (B, To, D) the start padded
            return
        self.states[where] = self.start_states[idx]
        self.feats[where] = self.start_feats[idx]
        self.episode_feats[where], self.episode_states[where] = self.start_feats[idx], self.start_states[idx]
        self.history[where] = self.start_feats[idx][:, None].repeat(1, self.obs_horizon, 1)

    def _draw(self, n: int) -> torch.Tensor:
        return torch.randint(len(self.start_feats), (n,), generator=self.generator, device="cpu").to(self.device)

    def reset(self, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Start every env from random starts (or start indices (B,)); returns the condition (B, To, D)."""
        self._assign(self._draw(self.num_envs) if starts is None else starts.to(self.device))
        self.elapsed.zero_()
        return self.history.clone()

    def _split(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: states[..., sl] for k, sl in self.slices.items()}

    @torch.no_grad()
    def step(self, chunk: torch.Tensor) -> DreamStep:
        """Predict the chunk's frames (B, Te, S), filter each through the RSSM posterior; reward at the chunk's end."""
        frames = self.dynamics.predict(self.states, chunk, self.generator)  # (B, Te, S)
        embeds = self.model.embed(self._split(frames))  # (B, Te, E)
        not_first = torch.zeros(len(chunk), dtype=torch.bool, device=self.device)
        state = self.model.rssm.split_features(self.feats)
        visited = []
        for j in range(chunk.shape[1]):
            state, _ = self.model.rssm.obs_step(state, chunk[:, j], embeds[:, j], not_first, sample=False)
            visited.append(state.features())
        self.states, self.feats = frames[:, -1], visited[-1]
        # the last To filtered frames, as the replanning loop in the real env keeps them
        self.history = torch.cat([self.history, torch.stack(visited[-self.obs_horizon:], 1)], 1)[:, -self.obs_horizon:]
        self.elapsed += chunk.shape[1]
        if self.state_reward is not None:
            prob = self.state_reward(self.states, self.episode_states)
        else:
            prob = self.reward_fn(self.feats, self.episode_feats)
        terminated = prob > self.success_threshold  # a claimed success ends the episode, paid only where
        succeeded = terminated if self.support is None else terminated & self.support(self.states)  # real ones were
        truncated = ~terminated & (self.elapsed >= self.max_episode_steps)
        ends = terminated | truncated
        final_obs = self.history.clone()
        if ends.any():
            self._assign(self._draw(int(ends.sum())), ends)
            self.elapsed[ends] = 0
        return DreamStep(obs=self.history.clone(), final_obs=final_obs, reward=succeeded.float(),
                         success_prob=prob, terminated=terminated, truncated=truncated)


@torch.no_grad()
def state_imagined_successes(env_kwargs: dict, act: ChunkFn | None, starts: torch.Tensor, start_states: torch.Tensor,
                             *, repeats: int, max_episode_steps: int, execute: int, obs_horizon: int = 1,
                             replay: list[torch.Tensor] | None = None) -> torch.Tensor:
    """Imagined outcomes (repeats, N) from paired starts (N, D) and states (N, S), each `repeats` times.

    `env_kwargs` are StateDreamEnv's (model, dynamics, reward, obs_keys, ...); the episodes are the
    policy `act`'s, or with `replay` each real episode's executed actions (L_i, A), then zeros.
    """
    if replay is not None and len(replay) != len(starts):
        raise ValueError(f"{len(starts)} starts but {len(replay)} action sequences")
    tiled, tiled_states = starts.repeat(repeats, 1), start_states.repeat(repeats, 1)  # start i at rows i, N+i, ...
    env = StateDreamEnv(start_feats=tiled, start_states=tiled_states, num_envs=len(tiled),
                        max_episode_steps=max_episode_steps, obs_horizon=obs_horizon, **env_kwargs)
    if replay is not None:
        act = replay_chunks(replay, repeats=repeats, max_episode_steps=max_episode_steps, execute=execute,
                            device=starts.device)
    success, _ = imagine_episodes(env, act, torch.arange(len(tiled), device=starts.device), execute)
    return success.view(repeats, len(starts))

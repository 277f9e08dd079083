"""Imagination in the world model's prior: a batch of imagined episodes in the RSSM's latent space (the paper's).

Nothing here touches a simulator: start states are features of real frames taken from the
datasets, a chunk of actions is executed by rolling the world model's prior (its latents' modes), and
the reward is the latent success classifier's verdict on the state at the end of the chunk, given
the episode's start state (a start-conditioned classifier reads it; others ignore it).
"""
from __future__ import annotations

import torch

from diwa.imagination.base import ChunkFn, DreamStep, RewardFn, imagine_episodes, replay_chunks
from diwa.world_model.rssm import WorldModel


class DreamEnv:
    """`num_envs` imagined episodes that auto-reset to random start features; one step executes a chunk."""

    def __init__(self, model: WorldModel, reward_fn: RewardFn, start_feats: torch.Tensor, *, num_envs: int,
                 max_episode_steps: int, obs_horizon: int = 1, success_threshold: float = 0.5,
                 success_frames: int = 1, generator: torch.Generator | None = None) -> None:
        if start_feats.ndim != 2 or len(start_feats) == 0:
            raise ValueError(f"start_feats must be (N, D) with N >= 1, got shape {tuple(start_feats.shape)}")
        if success_frames < 1:
            raise ValueError(f"success_frames must be >= 1, got {success_frames}")
        self.model, self.reward_fn = model.eval(), reward_fn
        self.start_feats = start_feats
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.success_threshold = success_threshold
        self.success_frames = success_frames  # success must hold on the last this-many imagined frames of a chunk
        self.generator = generator
        self.device = start_feats.device
        self.obs_horizon = obs_horizon
        self.history = torch.zeros(num_envs, obs_horizon, start_feats.shape[1], device=self.device)  # (B, To, D)
        self.episode_starts = torch.zeros(num_envs, start_feats.shape[1], device=self.device)  # (B, D)
        self.elapsed = torch.zeros(num_envs, dtype=torch.long, device=self.device)

    def _draw_starts(self, n: int) -> torch.Tensor:
        idx = torch.randint(len(self.start_feats), (n,), generator=self.generator, device="cpu")
        return self.start_feats[idx.to(self.device)]

    def reset(self, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Start every env from a random start state (or the given ones, (B, D)); returns the condition (B, To, D)."""
        if starts is None:
            starts = self._draw_starts(self.num_envs)
        elif starts.shape != (self.num_envs, self.start_feats.shape[1]):
            raise ValueError(f"starts must be ({self.num_envs}, {self.start_feats.shape[1]}), got {tuple(starts.shape)}")
        self.history = starts[:, None].repeat(1, self.obs_horizon, 1)  # the start padded, as in training
        self.episode_starts = starts.clone()
        self.elapsed.zero_()
        return self.history.clone()

    @torch.no_grad()
    def step(self, chunk: torch.Tensor) -> DreamStep:
        """Execute actions (B, Te, A) in the prior; reward and terminate by the classifier at the chunk's end."""
        rssm = self.model.rssm
        state = rssm.split_features(self.history[:, -1])
        visited = []
        for j in range(chunk.shape[1]):
            state = rssm.img_step(state, chunk[:, j], False)  # the latents' modes (sampling them fine-tuned worse)
            visited.append(state.features())
        self.elapsed += chunk.shape[1]
        # P(success) on the last `success_frames` frames (B, k); the weakest of them decides (k = 1: the chunk's end)
        last = torch.stack(visited[-self.success_frames:], 1)  # (B, k, D)
        starts = self.episode_starts[:, None].expand_as(last)  # (B, k, D)
        prob = self.reward_fn(last.flatten(0, 1), starts.flatten(0, 1)).view(last.shape[:2]).min(1).values
        terminated = prob > self.success_threshold
        truncated = ~terminated & (self.elapsed >= self.max_episode_steps)
        ends = terminated | truncated
        # The last To imagined frames, as the replanning loop in the real env keeps the last To filtered ones.
        self.history = torch.cat([self.history, torch.stack(visited, 1)], 1)[:, -self.obs_horizon:]
        final_obs = self.history.clone()
        if ends.any():
            fresh = self._draw_starts(int(ends.sum()))  # (E, D)
            self.history[ends] = fresh[:, None].repeat(1, self.obs_horizon, 1)
            self.episode_starts[ends] = fresh
            self.elapsed[ends] = 0
        return DreamStep(obs=self.history.clone(), final_obs=final_obs, reward=terminated.float(), success_prob=prob,
                         terminated=terminated, truncated=truncated)


@torch.no_grad()
def imagined_successes(model: WorldModel, reward_fn: RewardFn, act: ChunkFn, starts: torch.Tensor, *, repeats: int,
                       max_episode_steps: int, execute: int, obs_horizon: int = 1, success_threshold: float = 0.5,
                       success_frames: int = 1) -> torch.Tensor:
    """Imagined outcomes (repeats, N) of `act` from each of N start features (N, D), every start `repeats` times."""
    tiled = starts.repeat(repeats, 1)  # (R*N, D), start i at rows i, N+i, ...
    env = DreamEnv(model, reward_fn, tiled, num_envs=len(tiled), max_episode_steps=max_episode_steps,
                   obs_horizon=obs_horizon, success_threshold=success_threshold, success_frames=success_frames)
    success, _ = imagine_episodes(env, act, tiled, execute)
    return success.view(repeats, len(starts))


@torch.no_grad()
def replayed_successes(model: WorldModel, reward_fn: RewardFn, starts: torch.Tensor, actions: list[torch.Tensor], *,
                       repeats: int, max_episode_steps: int, execute: int, success_threshold: float = 0.5,
                       success_frames: int = 1) -> torch.Tensor:
    """Imagined outcomes (repeats, N) of replaying each real episode's executed actions (L_i, A) from its start (N, D).

    The same success rule as fine-tuning (the classifier at chunk ends); after a real episode's last
    action the replay holds still (zero actions) until the step limit, as a finished real episode would.
    """
    if len(actions) != len(starts):
        raise ValueError(f"{len(starts)} starts but {len(actions)} action sequences")
    tiled = starts.repeat(repeats, 1)
    env = DreamEnv(model, reward_fn, tiled, num_envs=len(tiled), max_episode_steps=max_episode_steps,
                   success_threshold=success_threshold, success_frames=success_frames)
    replay = replay_chunks(actions, repeats=repeats, max_episode_steps=max_episode_steps, execute=execute,
                           device=starts.device)
    success, _ = imagine_episodes(env, replay, tiled, execute)
    return success.view(repeats, len(starts))

"""What every imagination shares: the step it returns, the interface of a batch of envs, and episode runners.

A policy is fine-tuned and judged in an `ImaginedEnv`: a batch of `num_envs` episodes that auto-reset,
one `step` executing one action chunk per env. The RSSM-prior env (`prior.DreamEnv`), the state env
(`state.StateDreamEnv`) and the online baseline's real simulators (`rl.online.RealEnvBatch`) all satisfy it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import torch

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # features (B, D), episode starts (B, D) -> P (B,)
ChunkFn = Callable[[torch.Tensor], torch.Tensor]  # condition (B, To, D) -> action chunk (B, Ta, A)


@dataclass
class DreamStep:
    """What one chunk step of a batch of envs returns; all tensors (B, ...)."""

    obs: torch.Tensor  # (B, To, D) the policy's condition for the next decision (fresh starts where episodes ended)
    final_obs: torch.Tensor  # (B, To, D) the condition the chunk reached, before any reset (for bootstrapping)
    reward: torch.Tensor  # (B,) 1.0 where the chunk ended in success
    success_prob: torch.Tensor  # (B,) the reward's probability of success
    terminated: torch.Tensor  # (B,) bool: the episode ended, in success (reward 1) or halted as a failure (reward 0)
    truncated: torch.Tensor  # (B,) bool: episode step limit reached without success


@runtime_checkable
class ImaginedEnv(Protocol):
    """A batch of auto-resetting episodes stepped one action chunk at a time (what fine-tuning runs PPO in)."""

    num_envs: int
    max_episode_steps: int
    device: torch.device

    def reset(self, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Start every env (from random starts, or the given ones); returns the condition (B, To, D)."""
        ...

    def step(self, chunk: torch.Tensor) -> DreamStep:
        """Execute one chunk (B, Te, A) in every env; ended episodes restart."""
        ...


@torch.no_grad()
def imagine_episodes(env: ImaginedEnv, act: ChunkFn, starts: torch.Tensor,
                     execute: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One episode per start (what env.reset takes: DreamEnv start features (B, D), StateDreamEnv start
    indices (B,)), run to success or the step limit; returns success (B,) and length (B,)."""
    obs = env.reset(starts)
    success = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
    done = torch.zeros_like(success)
    length = torch.full((env.num_envs,), env.max_episode_steps, dtype=torch.long, device=env.device)
    steps = 0
    while not done.all():
        out = env.step(act(obs)[:, :execute])
        steps += execute
        newly = (out.reward > 0) & ~done  # a success (a halted episode ends unpaid)
        success |= newly
        length[newly] = steps
        done |= out.terminated | out.truncated
        obs = out.obs
    return success, length


def replay_chunks(actions: list[torch.Tensor], *, repeats: int, max_episode_steps: int, execute: int,
                  device: torch.device | str) -> ChunkFn:
    """A ChunkFn replaying each episode's actions (L_i, A), tiled `repeats` times, then zeros to the step limit.

    One shared clock: an env that ended is auto-reset by its env, and imagine_episodes ignores it after.
    """
    action_dim = actions[0].shape[-1]
    padded = torch.zeros(len(actions), max_episode_steps, action_dim, device=device)  # (N, L, A)
    for i, a in enumerate(actions):
        padded[i, : len(a)] = a[:max_episode_steps].to(device)
    tiled_actions = padded.repeat(repeats, 1, 1)  # (R*N, L, A)
    position = {"step": 0}

    def replay(_: torch.Tensor) -> torch.Tensor:
        lo = position["step"]
        position["step"] += execute
        chunk = tiled_actions[:, lo: lo + execute]
        if chunk.shape[1] < execute:
            chunk = torch.cat([chunk, chunk.new_zeros(len(chunk), execute - chunk.shape[1], action_dim)], 1)
        return chunk

    return replay


@torch.no_grad()
def filtered_successes(reward_fn: RewardFn, episodes: list[torch.Tensor], *, execute: int,
                       success_threshold: float = 0.5, success_frames: int = 1) -> torch.Tensor:
    """Fine-tuning's success rule on real episodes' filtered frames (L_i+1, D): does it fire at a chunk end? (N,) bool.

    The chunk ends are frames execute, 2*execute, ... and the episode's last frame (where a real
    success ended it); frame 0 is each episode's start. A reward that is right on real states fires
    on the episodes that succeeded for real and on no others.
    """
    fired = torch.zeros(len(episodes), dtype=torch.bool)
    for i, feats in enumerate(episodes):
        ends = sorted({*range(execute, len(feats), execute), len(feats) - 1} - {0})
        if not ends:
            continue
        probs = reward_fn(feats, feats[:1].expand_as(feats))  # (L+1,) every frame, against the episode's start
        fired[i] = any(bool(probs[max(t - success_frames + 1, 1): t + 1].min() > success_threshold) for t in ends)
    return fired

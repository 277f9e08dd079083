"""Several skills' imagined envs as one batch for one language-conditioned policy (finetune_language).

Fine-tuning the language policy runs one PPO over every skill at once: each skill keeps its own
imagination (its starts, its classifier as the reward), and every env carries the embedding of
the instruction it follows, appended to the features of each observation frame, as the policy
was trained (`language.flat.with_instruction`).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

from diwa.imagination import DreamStep, ImaginedEnv


class InstructedEnvs:
    """Skill envs side by side (env i of skill s at rows offset_s + i); the condition is (B, To, D + E)."""

    def __init__(self, envs: Sequence[ImaginedEnv], embeddings: Sequence[torch.Tensor]) -> None:
        if not envs or len(envs) != len(embeddings):
            raise ValueError(f"need one embedding table per env batch, got {len(envs)} batches and "
                             f"{len(embeddings)} tables")
        for i, (env, emb) in enumerate(zip(envs, embeddings, strict=True)):
            if emb.ndim != 2 or len(emb) != env.num_envs:
                raise ValueError(f"batch {i}: expected embeddings ({env.num_envs}, E), got {tuple(emb.shape)}")
        self.envs = list(envs)
        self.sizes = [env.num_envs for env in envs]
        self.num_envs = sum(self.sizes)
        self.max_episode_steps = max(env.max_episode_steps for env in envs)
        self.device = envs[0].device
        self.embedding = torch.cat([e.to(self.device, torch.float32) for e in embeddings])  # (B, E)
        self.skill = torch.cat([torch.full((n,), i, device=self.device) for i, n in enumerate(self.sizes)])  # (B,)

    def _condition(self, obs: torch.Tensor) -> torch.Tensor:
        """Features (B, To, D) -> (B, To, D + E) with each env's instruction on every frame."""
        return torch.cat([obs, self.embedding[:, None].expand(-1, obs.shape[1], -1)], dim=-1)

    def reset(self, starts: torch.Tensor | None = None) -> torch.Tensor:
        """Reset every batch (from random starts, or `starts` split by batch); returns the condition (B, To, D + E)."""
        parts = [None] * len(self.envs) if starts is None else list(starts.split(self.sizes))
        return self._condition(torch.cat([env.reset(s) for env, s in zip(self.envs, parts, strict=True)]))

    def step(self, chunk: torch.Tensor) -> DreamStep:
        """Execute one chunk (B, Te, A): each batch its rows."""
        outs = [env.step(c) for env, c in zip(self.envs, chunk.split(self.sizes), strict=True)]
        cat = {k: torch.cat([getattr(o, k) for o in outs]) for k in
               ("obs", "final_obs", "reward", "success_prob", "terminated", "truncated")}
        return DreamStep(obs=self._condition(cat["obs"]), final_obs=self._condition(cat["final_obs"]),
                         reward=cat["reward"], success_prob=cat["success_prob"], terminated=cat["terminated"],
                         truncated=cat["truncated"])

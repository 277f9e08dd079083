"""Training the LAD planner on the demos of every skill at once: plan windows, the loop, checkpoints."""
from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diwa.config import LanguageConfig
from diwa.guards import (CheckpointError, check_finite_checkpoint, check_finite_loss, check_finite_params,
                         read_checkpoint, rebuilding, rerun_hint)
from diwa.language.planner import LatentPlanner

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class PlanWindows:
    """One sample per demo frame t: state (N, D) = features t, next_features (N, H, D) = features t+1..t+H,
    actions (N, H, A) = actions t..t+H-1 (both padded at the episode's end with its last entry), skill (N,) ids."""

    state: np.ndarray
    next_features: np.ndarray
    actions: np.ndarray
    skill: np.ndarray


def plan_windows(episodes: Sequence[tuple[int, np.ndarray, np.ndarray]], horizon: int) -> PlanWindows:
    """Plan windows of (skill id, features (T or T+1, D), actions (T, A)) episodes."""
    if not episodes:
        raise ValueError("plan_windows needs at least one episode")
    states, nexts, acts, skills = [], [], [], []
    for i, (skill, feats, actions) in enumerate(episodes):
        feats, actions = np.asarray(feats, np.float32), np.asarray(actions, np.float32)
        steps = len(actions)
        if feats.ndim != 2 or actions.ndim != 2 or steps == 0 or len(feats) not in (steps, steps + 1):
            raise ValueError(f"episode {i}: expected features (T or T+1, D) and actions (T, A) with T >= 1, "
                             f"got {feats.shape} and {actions.shape}")
        t = np.arange(steps)[:, None]  # (T, 1)
        offsets = np.arange(horizon)[None]  # (1, H)
        states.append(feats[:steps])
        nexts.append(feats[np.clip(t + 1 + offsets, None, len(feats) - 1)])
        acts.append(actions[np.clip(t + offsets, None, steps - 1)])
        skills.append(np.full(steps, skill, dtype=np.int64))
    return PlanWindows(np.concatenate(states), np.concatenate(nexts), np.concatenate(acts), np.concatenate(skills))


class InstructionSampler:
    """Draws, per sample, one training phrasing of its skill: token rows from a cached embedding table, with
    Gaussian noise of std `noise` added (0: none, and no random numbers drawn for it)."""

    def __init__(self, tokens: torch.Tensor, mask: torch.Tensor, rows_per_skill: Sequence[Sequence[int]],
                 noise: float = 0.0) -> None:
        if any(len(rows) == 0 for rows in rows_per_skill):
            raise ValueError("every skill needs at least one training instruction")
        self.tokens, self.mask, self.noise = tokens, mask, noise  # (M, L, E), (M, L)
        width = max(len(r) for r in rows_per_skill)
        table = torch.tensor([list(r) + [r[0]] * (width - len(r)) for r in rows_per_skill])  # (S, width)
        self.table, self.counts = table.to(tokens.device), torch.tensor([len(r) for r in rows_per_skill],
                                                                        device=tokens.device)

    def __call__(self, skill: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens (B, L, E) and mask (B, L) of a random phrasing of each sample's skill (B,)."""
        pick = (torch.rand(skill.shape, generator=generator, device=skill.device) * self.counts[skill]).long()
        rows = self.table[skill, pick]
        tokens = self.tokens[rows]  # (B, L, E)
        if self.noise > 0:
            tokens = tokens + self.noise * torch.randn(tokens.shape, generator=generator, device=tokens.device)
        return tokens, self.mask[rows]


def train_planner(planner: LatentPlanner, windows: PlanWindows, sampler: InstructionSampler, cfg: LanguageConfig, *,
                  seed: int, device: torch.device | str = "cpu",
                  on_epoch: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Fit normalisers and principal axes, then AdamW with cosine decay and an EMA (loaded at the end) whose
    decay warms up as min(ema_decay, (1 + step) / (10 + step)), so short runs are not averaged with their start.

    Every epoch visits the windows once in a fresh shuffled order; each sample gets a random
    training phrasing of its skill. Returns {"final_loss", "epochs", "steps", "losses"}.
    """
    device = torch.device(device)
    planner.to(device)
    state = torch.as_tensor(windows.state).to(device)
    nexts = torch.as_tensor(windows.next_features).to(device)
    actions = torch.as_tensor(windows.actions).to(device)
    skill = torch.as_tensor(windows.skill).to(device)
    planner.fit_normalizers(state, actions.reshape(-1, actions.shape[-1]))
    n = len(state)
    per_epoch = math.ceil(n / cfg.batch)
    total = cfg.epochs * per_epoch
    opt = torch.optim.AdamW(planner.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=cfg.lr_final)
    shuffle = torch.Generator().manual_seed(seed)
    noise = torch.Generator(device=device).manual_seed(seed + 1)
    ema = copy.deepcopy(planner).requires_grad_(False)
    losses: list[float] = []
    planner.train()
    for epoch in range(cfg.epochs):
        perm = torch.randperm(n, generator=shuffle).to(device)
        total_loss = 0.0
        for b in range(per_epoch):
            idx = perm[b * cfg.batch:(b + 1) * cfg.batch]
            tokens, mask = sampler(skill[idx], noise)
            loss = planner.loss(state[idx], nexts[idx], actions[idx], tokens, mask, generator=noise)
            value = loss.item()
            check_finite_loss("planner", epoch * per_epoch + b + 1, {"loss": value}, "lower language.lr?")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            _ema_update(ema, planner, min(cfg.ema_decay, (1 + sched.last_epoch) / (10 + sched.last_epoch)))
            total_loss += value
        losses.append(total_loss / per_epoch)
        if on_epoch is not None:
            on_epoch(epoch, losses[-1])
    planner.load_state_dict(ema.state_dict())
    check_finite_params("planner", planner, "lower language.lr?")
    planner.eval()
    return {"final_loss": losses[-1], "epochs": cfg.epochs, "steps": total, "losses": losses}


@torch.no_grad()
def _ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    for e, m in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(m, 1.0 - decay)
    for e, m in zip(ema.buffers(), model.buffers(), strict=True):
        e.copy_(m)


def planner_checkpoint(planner: LatentPlanner, skills: Sequence[str],
                       projection: dict[str, Any] | None = None) -> dict[str, Any]:
    """Plain tensors and primitives: weights, config, dims, the skills it was trained on (in id order) and, when
    it reads projected instructions, the projection's state."""
    extra = {} if projection is None else {"instruction_projection": projection}
    return {**extra, "format": CHECKPOINT_FORMAT, "config": planner.cfg.model_dump(mode="json"),
            "feature_dim": planner.feature_dim, "action_dim": planner.action_dim, "token_dim": planner.token_dim,
            "skills": list(skills), "state_dict": {k: v.detach().cpu().clone() for k, v in planner.state_dict().items()}}


def load_planner(path_or_dict: str | Path | dict[str, Any], device: torch.device | str = "cpu",
                 made_by: str | None = None) -> tuple[LatentPlanner, list[str]]:
    """The planner and its skills from `planner_checkpoint` output, in eval mode on `device`."""
    ckpt, where = path_or_dict, "planner checkpoint"
    if not isinstance(ckpt, dict):
        ckpt, where = read_checkpoint(path_or_dict, made_by=made_by), str(path_or_dict)
    missing = [k for k in ("format", "config", "feature_dim", "action_dim", "token_dim", "skills", "state_dict")
               if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: not a planner checkpoint (missing {', '.join(missing)}){rerun_hint(made_by)}")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{where}: planner checkpoint format {ckpt['format']} (this code reads "
                              f"{CHECKPOINT_FORMAT}){rerun_hint(made_by)}")
    with rebuilding(where, "planner", made_by):
        planner = LatentPlanner(LanguageConfig.model_validate(ckpt["config"]), ckpt["feature_dim"],
                                ckpt["action_dim"], ckpt["token_dim"])
        planner.load_state_dict(ckpt["state_dict"])
    check_finite_checkpoint(where, planner, made_by)
    return planner.to(device).eval(), list(ckpt["skills"])

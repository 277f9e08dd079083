"""Behaviour-cloning pretraining of a chunk policy: chunking demos, the training loop with EMA, checkpoints."""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from diwa.config import PolicyConfig
from diwa.guards import (CheckpointError, check_finite_checkpoint, check_finite_loss, check_finite_params,
                         read_checkpoint, rebuilding, rerun_hint)
from diwa.policy.base import ChunkPolicy
from diwa.policy.diffusion import DiffusionPolicy
from diwa.policy.gaussian import GaussianPolicy

CHECKPOINT_FORMAT = 1


def make_chunks(episodes_feats: Sequence[np.ndarray], episodes_actions: Sequence[np.ndarray], obs_horizon: int,
                chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """One sample per frame t of every episode: cond (N, To, D) = features t-To+1..t (the start padded
    with frame 0) and actions (N, Ta, A) = actions t..t+Ta-1 (the end padded with the last action)."""
    if len(episodes_feats) != len(episodes_actions):
        raise ValueError(f"{len(episodes_feats)} feature episodes but {len(episodes_actions)} action episodes")
    if not episodes_feats:
        raise ValueError("make_chunks needs at least one episode")
    conds, acts = [], []
    for i, (feats, actions) in enumerate(zip(episodes_feats, episodes_actions, strict=True)):
        feats, actions = np.asarray(feats), np.asarray(actions)
        if feats.ndim != 2 or actions.ndim != 2 or len(feats) != len(actions) or len(feats) == 0:
            raise ValueError(f"episode {i}: expected features (T, D) and actions (T, A) with the same T >= 1, "
                             f"got {feats.shape} and {actions.shape}")
        steps = np.arange(len(feats))[:, None]  # (T, 1)
        obs_idx = np.clip(steps + np.arange(1 - obs_horizon, 1)[None], 0, None)  # (T, To)
        act_idx = np.clip(steps + np.arange(chunk)[None], None, len(actions) - 1)  # (T, Ta)
        conds.append(feats[obs_idx])
        acts.append(actions[act_idx])
    return np.concatenate(conds).astype(np.float32), np.concatenate(acts).astype(np.float32)


def build_policy(cfg: PolicyConfig, cond_dim: int, action_dim: int, *, seed: int | None = None) -> ChunkPolicy:
    """GaussianPolicy for backbone "gaussian", else DiffusionPolicy; with `seed`, initialised from it
    (the global torch RNG is left as it was)."""
    cls = GaussianPolicy if cfg.backbone == "gaussian" else DiffusionPolicy
    if seed is None:
        return cls(cfg, cond_dim, action_dim)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(cfg, cond_dim, action_dim)


def make_ema(policy: torch.nn.Module, decay: float) -> AveragedModel:
    """An exponential moving average of the weights and buffers; its first update copies the model."""
    return AveragedModel(policy, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def train_policy(policy: ChunkPolicy, cond: np.ndarray | torch.Tensor, actions: np.ndarray | torch.Tensor,
                 cfg: PolicyConfig, *, seed: int, device: torch.device | str = "cpu",
                 on_epoch: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Fit the normalisers, then train on cond (N, To, D) and actions (N, Ta, A) with AdamW.

    The learning rate decays by a cosine from cfg.lr to cfg.lr_final over all steps; every epoch
    visits the data once in a fresh shuffled order (the last minibatch may be smaller). From epoch
    index cfg.ema_start_epoch (0-based) an EMA of the weights is updated after every step, and at the
    end the EMA weights are loaded into `policy` (so the given policy is the EMA one; when training
    ends before ema_start_epoch it keeps the raw weights). `on_epoch(epoch, mean_loss)` is called
    after every epoch (0-based). The policy is left on `device` in eval mode. A NaN/Inf minibatch loss or
    final weight is a NonFiniteError.
    Returns {"final_loss", "epochs", "steps", "losses" (mean minibatch loss per epoch), "ema"}.
    """
    device = torch.device(device)
    policy.to(device)
    cond_t = torch.as_tensor(cond, dtype=torch.float32).to(device)
    act_t = torch.as_tensor(actions, dtype=torch.float32).to(device)
    if len(cond_t) != len(act_t) or len(cond_t) == 0:
        raise ValueError(f"cond and actions must hold the same number (>= 1) of samples, "
                         f"got {len(cond_t)} and {len(act_t)}")
    policy.fit_normalizers(cond_t, act_t)
    n = len(cond_t)
    per_epoch = math.ceil(n / cfg.batch)
    total = cfg.epochs * per_epoch
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=cfg.lr_final)
    shuffle = torch.Generator().manual_seed(seed)
    noise = torch.Generator(device=device).manual_seed(seed + 1)
    ema = make_ema(policy, cfg.ema_decay)
    ema_used = False
    losses: list[float] = []
    policy.train()
    for epoch in range(cfg.epochs):
        perm = torch.randperm(n, generator=shuffle).to(device)
        total_loss = 0.0
        for b in range(per_epoch):
            idx = perm[b * cfg.batch:(b + 1) * cfg.batch]
            loss = policy.loss(cond_t[idx], act_t[idx], generator=noise)
            value = loss.item()
            check_finite_loss("policy", epoch * per_epoch + b + 1, {"loss": value}, "lower policy.lr?")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if epoch >= cfg.ema_start_epoch:
                ema.update_parameters(policy)
                ema_used = True
            total_loss += value
        losses.append(total_loss / per_epoch)
        if on_epoch is not None:
            on_epoch(epoch, losses[-1])
    if ema_used:
        policy.load_state_dict(ema.module.state_dict())
    check_finite_params("policy", policy, "lower policy.lr?")
    policy.eval()
    return {"final_loss": losses[-1], "epochs": cfg.epochs, "steps": total, "losses": losses, "ema": ema_used}


def policy_checkpoint(policy: ChunkPolicy, cfg: PolicyConfig, cond_dim: int, action_dim: int) -> dict[str, Any]:
    """Plain tensors and primitives (loadable with torch.load(weights_only=True)): weights, config, dims."""
    return {
        "format": CHECKPOINT_FORMAT,
        "kind": policy.kind,
        "config": cfg.model_dump(mode="json"),
        "cond_dim": int(cond_dim),
        "action_dim": int(action_dim),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
    }


def load_policy(path_or_dict: str | Path | dict[str, Any], device: torch.device | str = "cpu",
                made_by: str | None = None) -> ChunkPolicy:
    """Rebuild a policy from `policy_checkpoint` output (a dict or a torch.save'd file), in eval mode on `device`;
    a damaged or non-finite one is a CheckpointError naming it and `made_by`, the stage that writes it."""
    ckpt, where = path_or_dict, "policy checkpoint"
    if not isinstance(ckpt, dict):
        ckpt, where = read_checkpoint(path_or_dict, made_by=made_by), str(path_or_dict)
    rerun = rerun_hint(made_by)
    missing = [k for k in ("format", "config", "cond_dim", "action_dim", "state_dict") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: not a policy checkpoint (missing {', '.join(missing)}){rerun}")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{where}: policy checkpoint format {ckpt['format']} (this code reads "
                              f"{CHECKPOINT_FORMAT}){rerun}")
    with rebuilding(where, "policy", made_by):
        cfg = PolicyConfig.model_validate(ckpt["config"])
        policy = build_policy(cfg, ckpt["cond_dim"], ckpt["action_dim"])
        policy.load_state_dict(ckpt["state_dict"])
    check_finite_checkpoint(where, policy, made_by)
    return policy.to(device).eval()

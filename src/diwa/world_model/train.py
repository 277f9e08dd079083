"""Building, training (with resumable state) and validating the world model."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from diwa.config import WorldModelConfig
from diwa.data.hdf5 import Episode
from diwa.data.sequences import SequenceBatch, SequenceSampler
from diwa.guards import (NonFiniteError, check_finite_checkpoint, check_finite_loss, cpu_state_dict, read_checkpoint,
                         rebuilding)
from diwa.world_model.rssm import WorldModel

LR_HINT = "lower world_model.lr?"


def build_world_model(obs_shapes: Mapping[str, tuple[int, ...]], action_dim: int, cfg: WorldModelConfig) -> WorldModel:
    """A WorldModel sized by `cfg`."""
    return WorldModel(obs_shapes, action_dim, deter=cfg.deter, stoch=cfg.stoch, classes=cfg.classes,
                      hidden=cfg.hidden, cnn_depth=cfg.cnn_depth, unimix=cfg.unimix,
                      embed_initial=cfg.embed_initial)


def fit_normalizers(model: WorldModel, episodes: list[Episode]) -> None:
    """Set each vector observation's mean/std from the training episodes."""
    for key in model.vector_keys:
        data = torch.from_numpy(np.concatenate([e.obs[key] for e in episodes])).float()
        model.normalizers[key].fit(data)


def batch_to_torch(batch: SequenceBatch, device: torch.device) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Observations (vectors float32, images uint8), actions and reset flags on `device`."""
    obs = {k: torch.from_numpy(v).to(device) for k, v in batch.obs.items()}
    obs = {k: v if v.dtype == torch.uint8 else v.float() for k, v in obs.items()}
    return obs, torch.from_numpy(batch.actions).float().to(device), torch.from_numpy(batch.is_first).to(device)


class WorldModelTrainer:
    """AdamW training of a WorldModel; `state_dict` holds everything needed to resume."""

    def __init__(self, model: WorldModel, cfg: WorldModelConfig, device: torch.device) -> None:
        self.model, self.cfg, self.device = model.to(device), cfg, device
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, eps=cfg.eps, weight_decay=cfg.weight_decay)
        # Cosine decay to lr_final over the step budget: the last steps refine rather than jitter.
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=cfg.steps,
                                                                    eta_min=cfg.lr_final)
        self.step = 0

    def _loss(self, batch: SequenceBatch, step: int):
        obs, actions, is_first = batch_to_torch(batch, self.device)
        try:
            return self.model.loss(obs, actions, is_first, kl_balance=self.cfg.kl_balance, kl_scale=self.cfg.kl_scale,
                                   free_nats=self.cfg.free_nats, recon_scale=self.cfg.recon_scale)
        except ValueError as err:  # torch.distributions refuses the NaN latent probabilities of diverged weights
            if "invalid values" not in str(err):
                raise
            raise NonFiniteError(f"world model: non-finite values in the forward pass at step {step} "
                                 f"({LR_HINT})") from None

    def train_step(self, batch: SequenceBatch) -> dict[str, float]:
        """One gradient step; returns the loss terms and the gradient norm."""
        self.model.train()
        loss, terms, _ = self._loss(batch, self.step + 1)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        values = {k: float(v.detach()) for k, v in terms.items()}
        check_finite_loss("world model", self.step, values, LR_HINT)
        return {**values, "grad_norm": float(grad_norm), "lr": self.optimizer.param_groups[0]["lr"]}

    @torch.no_grad()
    def validate(self, sampler: SequenceSampler, batches: int, batch_size: int) -> dict[str, float]:
        """Mean loss terms over `batches` held-out batches."""
        self.model.eval()
        sums: dict[str, float] = {}
        for _ in range(batches):
            _, terms, _ = self._loss(sampler.sample(batch_size), self.step)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) / batches
        return sums

    def state_dict(self) -> dict[str, Any]:
        """Model, optimizer and step (torch.load(weights_only=True) can read it)."""
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "step": self.step}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from `state_dict()`."""
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])


def model_checkpoint(model: WorldModel, cfg: WorldModelConfig, action_dim: int, extra: Mapping[str, Any] = ()) -> dict[str, Any]:
    """What a world-model file holds: weights (on the CPU) plus what is needed to rebuild the network."""
    return {"state_dict": cpu_state_dict(model), "config": cfg.model_dump(mode="json"),
            "obs_shapes": {k: list(v) for k, v in model.obs_shapes.items()}, "action_dim": action_dim, **dict(extra)}


def load_world_model(path: str, device: torch.device | str = "cpu",
                     made_by: str | None = None) -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild a WorldModel from a file written with `model_checkpoint` (weights_only load); a damaged or
    non-finite file is a CheckpointError naming it and `made_by`, the stage that writes it."""
    ckpt = read_checkpoint(path, made_by=made_by, map_location=device)
    with rebuilding(path, "world model", made_by):
        cfg = WorldModelConfig.model_validate(ckpt["config"])
        model = build_world_model({k: tuple(v) for k, v in ckpt["obs_shapes"].items()}, ckpt["action_dim"], cfg)
        model.load_state_dict(ckpt["state_dict"])
    check_finite_checkpoint(path, model, made_by)
    return model.to(device).eval(), ckpt

"""Diffusion (and Gaussian baseline) policies over action chunks, conditioned on world-model features."""
from diwa.policy.base import ChunkPolicy
from diwa.policy.diffusion import DiffusionPolicy
from diwa.policy.gaussian import GaussianPolicy
from diwa.policy.schedule import NoiseSchedule, ddim_timesteps
from diwa.policy.train import (
    build_policy,
    load_policy,
    make_chunks,
    policy_checkpoint,
    train_policy,
)

__all__ = ["ChunkPolicy", "DiffusionPolicy", "GaussianPolicy", "NoiseSchedule", "build_policy", "ddim_timesteps",
           "load_policy", "make_chunks", "policy_checkpoint", "train_policy"]

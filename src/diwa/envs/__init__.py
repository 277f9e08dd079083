"""Environments: PlayTable (MuJoCo), its skills, experts and play agent, and the registry.

Importing this package does not import MuJoCo, so a rendering backend can still be chosen first.
"""
import gymnasium as gym

from diwa.envs.contract import DiwaEnv, oracle_keys, oracle_view
from diwa.envs.registry import Agent, EnvSpec, check_skills, get_env_spec, register

if "diwa/PlayTable-v0" not in gym.registry:
    gym.register(id="diwa/PlayTable-v0", entry_point="diwa.envs.playtable:PlayTableEnv")

__all__ = ["Agent", "DiwaEnv", "EnvSpec", "check_skills", "get_env_spec", "oracle_keys", "oracle_view", "register"]

"""An environment registered from outside the diwa package (see README: "Register another environment").

params.yaml selects it with `env.name: external_env:register` (this folder on PYTHONPATH).
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from diwa.envs import EnvSpec


class PointReach(gym.Env):
    """A point in the unit square that must reach the right edge (skill 'reach_right')."""

    def __init__(self, obs_keys=("proprio", "scene"), image_size: int = 64, frame_skip: int = 1, skill=None,
                 **_: object) -> None:
        self.obs_keys, self.skill = tuple(obs_keys), skill
        self.observation_space = gym.spaces.Dict(
            {k: gym.spaces.Box(-1.0, 2.0, (2,), np.float32) for k in self.obs_keys})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.pos = np.zeros(2)
        self.start = np.zeros(2)

    def get_state(self) -> np.ndarray:
        return self.pos.copy()

    def set_state(self, state: np.ndarray) -> None:
        self.pos = np.array(state, dtype=np.float64)

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: self.pos.astype(np.float32) for k in self.obs_keys}

    def _info(self, skill) -> dict:
        return {"success": SKILLS[skill].success(self.start, self.pos)} if skill else {}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        self._skill = options.get("skill", self.skill)
        self.pos = self.np_random.uniform(0.0, 0.4, 2) if "state" not in options else np.array(options["state"])
        self.start = self.pos.copy()
        return self._obs(), self._info(self._skill)

    def step(self, action):
        self.pos = np.clip(self.pos + 0.05 * np.clip(action, -1, 1), 0.0, 1.0)
        info = self._info(self._skill)
        return self._obs(), float(info.get("success", False)), False, False, info


@dataclass(frozen=True)
class ReachRight:
    name: str = "reach_right"
    precondition: tuple = ()

    def success(self, start: np.ndarray, now: np.ndarray) -> bool:
        return bool(now[0] > 0.9)


SKILLS = {"reach_right": ReachRight()}


class GoRight:
    def __init__(self, rng: np.random.Generator, noise: float) -> None:
        self.rng, self.noise = rng, noise

    def act(self, env: PointReach) -> np.ndarray:
        return np.clip(np.array([1.0, 0.0]) + self.noise * self.rng.standard_normal(2), -1, 1)


class Wander:
    def __init__(self, rng: np.random.Generator, noise: float) -> None:
        self.rng = rng

    def act(self, env: PointReach) -> np.ndarray:
        return self.rng.uniform(-1, 1, 2)


def register() -> EnvSpec:
    """The EnvSpec diwa loads for `env.name: external_env:register`."""
    return EnvSpec(
        name="point_reach",
        make_env=PointReach,
        skills=SKILLS,
        make_expert=lambda skill, env, rng, noise: GoRight(rng, noise),
        make_play_agent=lambda rng, noise: Wander(rng, noise),
        obs_shapes={"proprio": (2,), "scene": (2,)},
        oracle_keys=("scene",),
        tracked_objects={"point_x": ("scene", slice(0, 1))},
    )

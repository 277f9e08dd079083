"""Environment registry: every stage reaches an environment through an `EnvSpec` looked up by name."""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, Mapping, Protocol

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from diwa.envs.contract import check_spec
from diwa.errors import ConfigError


class Agent(Protocol):
    """Anything that maps the env's current state to an action (experts, play agents)."""

    def act(self, env: Any) -> np.ndarray: ...


class SkillSpec(Protocol):
    """A skill: reset precondition and success oracle on scene states (start, now)."""

    name: str

    def success(self, start: np.ndarray, now: np.ndarray) -> bool: ...


@dataclass(frozen=True)
class EnvSpec:
    """What an environment supplies to diwa (the contract: diwa.envs.contract.DiwaEnv and docs/envs.md).

    `make_env(obs_keys, image_size, skill=None, **options)` returns a gymnasium env (`options`: params
    env.options, checked by `env_options` when params load) whose `reset` accepts `options={"skill": name}`
    (meet the precondition) and `options={"state": s}`, whose `info["success"]` is the skill's oracle on
    `oracle_keys`, and which offers `get_state()` / `set_state(state)` for exact replay.
    `make_expert(skill, env, rng, noise)` and `make_play_agent(rng, noise, **options)` return `Agent`s
    (`options`: params play.agent_options, the agent's own keyword settings). `play_options`, a pydantic
    model that forbids extra keys, checks those settings when params load; without one they pass unchecked.
    """

    name: str
    make_env: Callable[..., gym.Env]
    skills: Mapping[str, SkillSpec]
    make_expert: Callable[[str, gym.Env, np.random.Generator, float], Agent]
    make_play_agent: Callable[..., Agent]
    obs_shapes: Mapping[str, tuple[int, ...]]  # vector observation key -> shape, e.g. {"proprio": (8,)}
    images: Mapping[str, str] = field(default_factory=dict)  # image observation key -> the camera rendering it
    cameras: tuple[str, ...] = ()  # what render_camera accepts; the first renders evaluation strips
    oracle_keys: tuple[str, ...] | None = None  # vector keys the oracles read, concatenated (None: every one)
    tracked_objects: Mapping[str, tuple[str, slice]] = field(default_factory=dict)  # name -> (obs key, slice)
    play_options: type[BaseModel] | None = None  # the model of params play.agent_options (None: a plain dict)
    env_options: type[BaseModel] | None = None  # the model of params env.options (None: a plain dict)
    packages: tuple[str, ...] = ()  # distributions whose versions are part of the env (recorded by env_info)
    # skill -> {"train": phrasings, "heldout": phrasings}: what the language stages embed (embed_instructions)
    instructions: Mapping[str, Mapping[str, tuple[str, ...]]] = field(default_factory=dict)

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """Every observation key the env offers: the vector keys, then the image keys."""
        return (*self.obs_shapes, *self.images)


Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class PlayAgentOptions(BaseModel):
    """PlayTable's play.agent_options: the keyword settings of diwa.envs.play.PlayAgent, with its defaults."""

    model_config = ConfigDict(extra="forbid")

    abandon_prob: Probability = Field(0.2, description="Share of skill attempts abandoned midway.")
    fumble_prob: Probability = Field(0.0, description="Share of skill attempts aimed off target.")
    fumble_offset: list[float] = Field(
        [0.02, 0.06], min_length=2, max_length=2,
        description="[low, high] distance in m a fumbled attempt aims off target (0 <= low <= high).")
    tilt_prob: Probability = Field(0.0, description="Share of segments holding the palm tilted.")
    tilt_max: float = Field(0.6, ge=0.0, description="Largest roll and pitch of a tilted segment, in rad.")
    jitter_prob: Probability = Field(0.0, description="Share of segments with extra action noise.")
    jitter_std: float = Field(0.3, ge=0.0, description="Std of that noise.")

    @model_validator(mode="before")
    @classmethod
    def _removed_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and "partial_prob" in data:
            raise ValueError("partial_prob was removed (measured worse: docs/experiments.md)")
        return data

    @field_validator("fumble_offset")
    @classmethod
    def _check_offset(cls, v: list[float]) -> list[float]:
        if not 0.0 <= v[0] <= v[1]:
            raise ValueError(f"must be [low, high] with 0 <= low <= high, got {v}")
        return v


class PlayTableOptions(BaseModel):
    """PlayTable's env.options: the keyword settings of diwa.envs.playtable.PlayTableEnv, with its defaults."""

    model_config = ConfigDict(extra="forbid")

    frame_skip: int = Field(20, ge=1, description="Physics steps (2 ms each) per env step: 20 is 25 Hz control.")


_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec) -> EnvSpec:
    """Add (or replace) an environment under `spec.name`, after checking its declarations (a ConfigError)."""
    check_spec(spec)
    _REGISTRY[spec.name] = spec
    return spec


def _make_playtable(obs_keys: Any = ("proprio", "scene", "blocks"), image_size: int = 64, **kwargs: Any) -> gym.Env:
    """PlayTableEnv, imported here so that the spec exists without MuJoCo (the pin is checked on import)."""
    from diwa.envs.playtable import PlayTableEnv

    return PlayTableEnv(obs_keys=obs_keys, image_size=image_size, **kwargs)


def _playtable_expert(skill: str, env: gym.Env, rng: np.random.Generator, noise: float) -> Agent:
    from diwa.envs import experts

    return experts.make_expert(skill, env.unwrapped, rng, noise)


def _playtable_play_agent(rng: np.random.Generator, noise: float, **options: Any) -> Agent:
    from diwa.envs import play

    return play.PlayAgent(rng, noise, **options)


def _playtable() -> EnvSpec:
    from diwa.envs import layout, skills
    from diwa.language.instructions import PLAYTABLE

    tracked = {name: ("scene", slice(i, i + 1)) for name, i in layout.SCENE_INDEX.items()}
    tracked.update({name: ("blocks", slice(7 * i, 7 * i + 3)) for i, name in enumerate(layout.BLOCKS)})
    return EnvSpec(
        name="playtable",
        make_env=_make_playtable,
        skills=skills.SKILLS,
        make_expert=_playtable_expert,
        make_play_agent=_playtable_play_agent,
        obs_shapes={"proprio": (layout.PROPRIO_DIM,), "scene": (layout.SCENE_DIM,), "blocks": (layout.BLOCKS_DIM,)},
        images={"rgb_static": "static_cam", "rgb_gripper": "gripper_cam"},
        cameras=("static_cam", "gripper_cam"),
        oracle_keys=("scene",),
        tracked_objects=tracked,
        play_options=PlayAgentOptions,
        env_options=PlayTableOptions,
        packages=("mujoco",),
        instructions=PLAYTABLE,
    )


_BUILTIN: dict[str, Callable[[], EnvSpec]] = {"playtable": _playtable}


def get_env_spec(name: str) -> EnvSpec:
    """The spec for a registered name, or for 'package.module:function' (the function returns an EnvSpec)."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _BUILTIN:
        return register(_BUILTIN[name]())
    if ":" not in name:
        known = sorted(set(_REGISTRY) | set(_BUILTIN))
        raise ConfigError(f"env.name: unknown environment {name!r} (registered: {', '.join(known)}; "
                          "or give 'package.module:function')")
    module_name, func_name = name.split(":", 1)
    try:
        factory = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"env.name: cannot import {name!r}: {err}") from None
    spec = factory()
    if not isinstance(spec, EnvSpec):
        raise ConfigError(f"env.name: {name!r} returned {type(spec).__name__}, expected diwa.envs.EnvSpec")
    check_spec(spec)
    _REGISTRY[name] = spec
    return spec


def play_options_model(name: str) -> type[BaseModel] | None:
    """The model of play.agent_options for env `name` (None: a plain dict); building a spec imports no MuJoCo."""
    return get_env_spec(name).play_options


def check_skills(spec: EnvSpec, skills: list[str], key: str = "demos.skills") -> None:
    """Raise a ConfigError naming the skills `spec` does not have (`key`: where the user gave them)."""
    unknown = [s for s in skills if s not in spec.skills]
    if unknown:
        raise ConfigError(f"{key}: {', '.join(unknown)} not in env {spec.name!r} "
                          f"(allowed: {', '.join(spec.skills)})")

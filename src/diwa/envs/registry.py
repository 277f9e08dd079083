"""Environment registry: every stage reaches an environment through an `EnvSpec` looked up by name."""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import gymnasium as gym
import numpy as np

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
    """What an environment supplies to diwa.

    `make_env(obs_keys, image_size, frame_skip, **kw)` returns a gymnasium env whose `reset` accepts
    `options={"skill": name}` (meet the precondition) and whose `info["success"]` is the oracle when a
    skill is set; the env also offers `get_state()` / `set_state(state)` for exact replay.
    `make_expert(skill, env, rng, noise)` and `make_play_agent(rng, noise, **options)` return `Agent`s
    (`options`: params play.agent_options, the agent's own keyword settings).
    """

    name: str
    make_env: Callable[..., gym.Env]
    skills: Mapping[str, SkillSpec]
    make_expert: Callable[[str, gym.Env, np.random.Generator, float], Agent]
    make_play_agent: Callable[..., Agent]
    obs_keys: tuple[str, ...]
    tracked_objects: Mapping[str, tuple[str, slice]] = field(default_factory=dict)  # name -> (obs key, slice)


_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec) -> EnvSpec:
    """Add (or replace) an environment under `spec.name`."""
    _REGISTRY[spec.name] = spec
    return spec


def _playtable() -> EnvSpec:
    from diwa.envs import experts, layout, play, playtable, skills

    tracked = {name: ("scene", slice(i, i + 1)) for name, i in layout.SCENE_INDEX.items()}
    tracked.update({name: ("blocks", slice(7 * i, 7 * i + 3)) for i, name in enumerate(layout.BLOCKS)})
    return EnvSpec(
        name="playtable",
        make_env=playtable.PlayTableEnv,
        skills=skills.SKILLS,
        make_expert=lambda skill, env, rng, noise: experts.make_expert(skill, env.unwrapped, rng, noise),
        make_play_agent=lambda rng, noise, **options: play.PlayAgent(rng, noise, **options),
        obs_keys=playtable.OBS_KEYS,
        tracked_objects=tracked,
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
    _REGISTRY[name] = spec
    return spec


def check_skills(spec: EnvSpec, skills: list[str]) -> None:
    """Raise a ConfigError naming the skills `spec` does not have."""
    unknown = [s for s in skills if s not in spec.skills]
    if unknown:
        raise ConfigError(f"demos.skills: {', '.join(unknown)} not in env {spec.name!r} "
                          f"(allowed: {', '.join(spec.skills)})")

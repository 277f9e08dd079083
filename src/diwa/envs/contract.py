"""The environment contract: what a gymnasium env must do for diwa, and the spec-level checks at registration.

An env reaches diwa through an `EnvSpec` (diwa.envs.registry). The spec declares, without building the env:
its vector observations and their shapes, its image observations and the camera each is rendered from, the
cameras `render_camera` accepts, which observation keys the skills' oracles read, and the model of the
env-specific `env.options` of params.yaml. `check_spec` checks those declarations when the spec is
registered; `diwa check-env NAME` (diwa.envs.check) checks a built env against them. docs/envs.md is the
long form of this contract.
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import gymnasium as gym
import numpy as np

from diwa.errors import ConfigError



class Declarations(Protocol):
    """What the checks here read of an `EnvSpec` (diwa.envs.registry), typed structurally so that this module
    does not import the registry that imports it."""

    name: str
    obs_shapes: Mapping[str, tuple[int, ...]]
    images: Mapping[str, str]
    cameras: Sequence[str]
    oracle_keys: Sequence[str] | None
    skills: Mapping[str, Any]
    tracked_objects: Mapping[str, tuple[str, slice]]

    @property
    def obs_keys(self) -> tuple[str, ...]: ...


@runtime_checkable
class DiwaEnv(Protocol):
    """What `EnvSpec.make_env(obs_keys, image_size, skill=None, **options)` returns (its `unwrapped`).

    Observations: `reset` and `step` return a dict holding exactly the asked `obs_keys`: a vector key as a
    float32 array of the spec's declared shape, an image key as (image_size, image_size, 3) uint8.
    Skills: `reset(options={"skill": name})` starts an episode that meets the skill's precondition, and then
    `info["success"]` (reset and every step) is the skill's oracle, `spec.skills[name].success(start, now)`,
    on `oracle_view` of the episode's first observation and of the current one.
    State: `get_state()` returns a float64 vector of the simulator, and `set_state(s)` restores it in place
    within the current episode (its skill, start observation and step count stay), so that the same actions
    from there give bit-identical observations, rewards and `info["success"]`; `reset(options={"state": s})`
    starts a new episode from `s`. Whatever the future depends on (velocities, controls, latched logic) is in it.
    Seeding: `reset(seed=k)` gives the same start for the same k (and skill), different starts for different
    k; the env draws all its randomness from gymnasium's `self.np_random`, never from global generators.
    """

    observation_space: gym.Space
    action_space: gym.Space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...

    def get_state(self) -> np.ndarray: ...

    def set_state(self, state: np.ndarray) -> None: ...


@runtime_checkable
class CameraEnv(Protocol):
    """An env with cameras (`EnvSpec.cameras` non-empty) also renders a named one."""

    def render_camera(self, camera: str) -> np.ndarray: ...  # (H, W, 3) uint8


def oracle_keys(spec: Declarations) -> tuple[str, ...]:
    """The observation keys the spec's oracles read, in order (every vector key when the spec names none)."""
    return tuple(spec.oracle_keys) if spec.oracle_keys is not None else tuple(spec.obs_shapes)


def oracle_view(obs: Mapping[str, np.ndarray], keys: Sequence[str]) -> np.ndarray:
    """What an oracle sees of observations: `keys` concatenated on the last axis; (..., sum of their dims)."""
    missing = [k for k in keys if k not in obs]
    if missing:
        raise KeyError(f"the oracle reads {', '.join(missing)}, not in the observations ({', '.join(obs)})")
    if len(keys) == 1:
        return np.asarray(obs[keys[0]])
    return np.concatenate([np.asarray(obs[k]) for k in keys], axis=-1)


def check_obs_keys(spec: Declarations, keys: Sequence[str], where: str, vector_only: bool = False) -> None:
    """Raise a ConfigError naming the keys of `where` that env `spec` does not observe (and the valid ones)."""
    valid = tuple(spec.obs_shapes) if vector_only else spec.obs_keys
    unknown = [k for k in keys if k not in valid]
    if unknown:
        kind = "vector observations" if vector_only else "observations"
        raise ConfigError(f"{where}: {', '.join(map(repr, unknown))} not among the {kind} of env {spec.name!r} "
                          f"(valid: {', '.join(valid)})")


def check_spec(spec: Declarations) -> None:
    """Raise a ConfigError naming the first inconsistency of a spec's declarations (checked at registration)."""
    where = f"env {spec.name!r}"
    if not spec.name:
        raise ConfigError("env spec: name must not be empty")
    if not spec.obs_shapes:
        raise ConfigError(f"{where}: obs_shapes must declare at least one vector observation")
    for key, shape in spec.obs_shapes.items():
        if not (isinstance(shape, tuple) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] >= 1):
            raise ConfigError(f"{where}: obs_shapes[{key!r}] must be a 1-D shape like (8,), got {shape!r}")
    both = sorted(set(spec.obs_shapes) & set(spec.images))
    if both:
        raise ConfigError(f"{where}: {', '.join(both)} declared as both a vector and an image observation")
    cameras = tuple(spec.cameras)
    for key, camera in spec.images.items():
        if camera not in cameras:
            raise ConfigError(f"{where}: image {key!r} is rendered from camera {camera!r}, not one of its "
                              f"cameras ({', '.join(cameras) or 'none declared'})")
    if spec.oracle_keys is not None:
        if not spec.oracle_keys:
            raise ConfigError(f"{where}: oracle_keys must name at least one key (None: every vector key)")
        check_obs_keys(spec, spec.oracle_keys, f"{where}: oracle_keys", vector_only=True)
    if not spec.skills:
        raise ConfigError(f"{where}: declares no skills")
    for name, skill in spec.skills.items():
        if not callable(getattr(skill, "success", None)):
            raise ConfigError(f"{where}: skill {name!r} has no success(start, now) oracle")
    for obj, (key, part) in spec.tracked_objects.items():
        if key not in spec.obs_shapes or not isinstance(part, slice):
            raise ConfigError(f"{where}: tracked_objects[{obj!r}] must be (a vector observation key, a slice), "
                              f"got ({key!r}, {part!r}) (vector keys: {', '.join(spec.obs_shapes)})")
        if len(range(spec.obs_shapes[key][0])[part]) == 0:
            raise ConfigError(f"{where}: tracked_objects[{obj!r}] slice {part} is empty in {key!r} "
                              f"of {spec.obs_shapes[key][0]} dims")
    for skill, splits in getattr(spec, "instructions", {}).items():
        if skill not in spec.skills:
            raise ConfigError(f"{where}: instructions for {skill!r}, not one of its skills ({', '.join(spec.skills)})")
        for split in ("train", "heldout"):
            phrasings = splits.get(split) if isinstance(splits, Mapping) else None
            if not phrasings or not all(isinstance(t, str) and t for t in phrasings):
                raise ConfigError(f"{where}: instructions[{skill!r}][{split!r}] must be non-empty phrasings")
    for field_name in ("make_env", "make_expert", "make_play_agent"):
        if not callable(getattr(spec, field_name)):
            raise ConfigError(f"{where}: {field_name} must be callable")

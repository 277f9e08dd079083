"""Recording episodes from an env and an agent: play data, expert demonstrations, motion statistics."""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping

import gymnasium as gym
import numpy as np

from diwa.data.hdf5 import Episode
from diwa.envs.registry import Agent, EnvSpec

MOTION_THRESHOLD = 2e-4  # per-frame change (m, or unit for lights) that counts as "moving"


def episode_rng(seed: int, stream: str, index: int) -> tuple[int, np.random.Generator]:
    """A reset seed and an agent RNG for episode `index` of `stream`, independent across streams."""
    seq = np.random.SeedSequence(entropy=seed, spawn_key=(zlib.crc32(stream.encode()), index))
    reset_seed = int(seq.generate_state(1)[0])
    return reset_seed, np.random.default_rng(seq.spawn(1)[0])


def record_episode(
    env: gym.Env,
    agent_factory: Callable[[gym.Env], Agent],
    *,
    seed: int,
    max_steps: int,
    options: dict[str, Any] | None = None,
    post_success_steps: int | None = None,
) -> tuple[Episode, bool]:
    """Run one episode; with `post_success_steps` set, stop that many frames after the first success.

    Frame t holds the observation and state before action t; the last frame's action is the one the
    agent chose there (not executed), so every stored frame has an action. An agent's `strategy` attribute
    (the scripted experts') is kept as the episode's strategy.
    """
    obs, info = env.reset(seed=seed, options=options)
    agent = agent_factory(env)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    actions, states, success = [], [], []
    first_success: int | None = None
    for t in range(max_steps):
        action = np.asarray(agent.act(env.unwrapped), dtype=np.float32)
        for k, v in obs.items():
            frames[k].append(v)
        actions.append(action)
        states.append(env.unwrapped.get_state())
        success.append(bool(info.get("success", False)))
        if success[-1] and first_success is None:
            first_success = t
        done_early = post_success_steps is not None and first_success is not None
        if (done_early and t - first_success >= post_success_steps) or t == max_steps - 1:
            break
        obs, _, _, _, info = env.step(action)
    episode = Episode(
        obs={k: np.stack(v) for k, v in frames.items()},
        actions=np.stack(actions),  # (T, A)
        states=np.stack(states),  # (T, S)
        success=np.array(success, dtype=bool),  # (T,)
        strategy=getattr(agent, "strategy", None),
    )
    return episode, first_success is not None


def play_episodes(spec: EnvSpec, env: gym.Env, *, episodes: int, steps: int, seed: int,
                  noise: float = 0.1, agent_options: Mapping[str, Any] | None = None) -> Iterator[Episode]:
    """Long task-agnostic episodes from the env's play agent (no success labels).

    An agent with `begin_episode(rng)` is kept across episodes (so it can balance what it plays
    with over the whole session); otherwise a new agent is made per episode.
    """
    agent: Agent | None = None
    for i in range(episodes):
        reset_seed, rng = episode_rng(seed, "play", i)
        if agent is not None and hasattr(agent, "begin_episode"):
            agent.begin_episode(rng)
        else:
            agent = spec.make_play_agent(rng, noise, **(agent_options or {}))
        episode, _ = record_episode(env, lambda e: agent, seed=reset_seed, max_steps=steps)
        episode.success = episode.strategy = None
        yield episode


@dataclass
class DemoStats:
    """What collecting one skill's demonstrations cost."""

    attempts: int = 0
    successes: int = 0

    @property
    def success_rate(self) -> float:
        """Expert success over all attempts."""
        return self.successes / max(self.attempts, 1)


def demo_episodes(spec: EnvSpec, env: gym.Env, skill: str, *, episodes: int, max_steps: int, seed: int,
                  noise: float, post_success_steps: int, keep_failures: bool = False,
                  stats: DemoStats | None = None) -> Iterator[Episode]:
    """`episodes` expert demonstrations of `skill`; failures are retried unless `keep_failures`."""
    stats = stats if stats is not None else DemoStats()
    kept = 0
    while kept < episodes:
        if stats.attempts >= 5 * episodes and stats.successes == 0:
            raise RuntimeError(f"expert for {skill!r} failed {stats.attempts} times in a row")
        reset_seed, rng = episode_rng(seed, f"demos/{skill}", stats.attempts)
        episode, ok = record_episode(
            env, lambda e: spec.make_expert(skill, e, rng, noise), seed=reset_seed, max_steps=max_steps,
            options={"skill": skill}, post_success_steps=post_success_steps)
        stats.attempts += 1
        stats.successes += ok
        if ok or keep_failures:
            kept += 1
            yield episode


def expert_success_rates(spec: EnvSpec, env: gym.Env, skills: list[str], *, episodes: int, max_steps: int,
                         seed: int, noise: float,
                         on_episode: Callable[[str, bool], None] | None = None) -> dict[str, float]:
    """Success rate of each skill's scripted expert from `episodes` random precondition starts."""
    rates = {}
    for skill in skills:
        wins = 0
        for i in range(episodes):
            reset_seed, rng = episode_rng(seed, f"experts/{skill}", i)
            _, ok = record_episode(env, lambda e: spec.make_expert(skill, e, rng, noise), seed=reset_seed,
                                   max_steps=max_steps, options={"skill": skill}, post_success_steps=0)
            wins += ok
            if on_episode is not None:
                on_episode(skill, ok)
        rates[skill] = wins / episodes
    return rates


def motion_fraction(episodes_obs: list[Mapping[str, np.ndarray]], tracked: Mapping[str, tuple[str, slice]],
                    threshold: float = MOTION_THRESHOLD) -> dict[str, float]:
    """Fraction of frame transitions in which each tracked object's (obs key, slice) changes by > threshold.

    Objects whose observation key was not recorded are left out.
    """
    fractions = {}
    for name, (key, sl) in tracked.items():
        if all(key in obs for obs in episodes_obs) and episodes_obs:
            deltas = np.concatenate([np.abs(np.diff(obs[key][:, sl], axis=0)) for obs in episodes_obs])  # (N, d)
            fractions[name] = float((deltas.max(axis=1) > threshold).mean())
    return fractions

"""Scripted experts succeed from random starts and are multimodal; the play agent covers every object."""
from __future__ import annotations

import numpy as np
import pytest

from diwa.data.collect import episode_rng, expert_success_rates, motion_fraction, play_episodes
from diwa.envs import get_env_spec
from diwa.envs.experts import make_expert
from diwa.envs.playtable import SCENE_INDEX, PlayTableEnv
from diwa.envs.skills import SKILLS

EPISODES = 10  # the 100-episode figure is in the issue note (`diwa experts --episodes 100`)


@pytest.fixture(scope="module")
def spec():
    return get_env_spec("playtable")


def test_every_expert_succeeds_from_random_starts(spec) -> None:
    env = spec.make_env(obs_keys=["proprio", "scene"])
    rates = expert_success_rates(spec, env, list(SKILLS), episodes=EPISODES, max_steps=72, seed=123, noise=0.1)
    assert min(rates.values()) >= 0.9, rates


@pytest.mark.parametrize("skill", list(SKILLS))
def test_experts_use_several_strategies_with_different_motions(skill: str) -> None:
    env = PlayTableEnv()
    paths: dict[str, list[np.ndarray]] = {}
    for i in range(12):
        reset_seed, rng = episode_rng(5, skill, i)
        env.reset(seed=reset_seed, options={"skill": skill})
        expert = make_expert(skill, env, rng, noise=0.1)
        path = []
        for _ in range(30):
            env.step(expert.act(env))
            path.append(env.ee_position() - env.object_positions()[_anchor(skill)])
        paths.setdefault(expert.strategy, []).append(np.array(path))
    assert len(paths) >= 2, f"{skill}: only {list(paths)}"
    # Strategies differ in how the gripper approaches the object, not just in their names.
    (a, pa), (b, pb) = list(paths.items())[:2]
    gap = np.abs(np.mean(pa, axis=0) - np.mean(pb, axis=0)).max()
    assert gap > 0.01, f"{skill}: {a} and {b} follow the same path"


def _anchor(skill: str) -> str:
    anchors = {"drawer": "drawer_handle", "slider": "slider_handle", "lightbulb": "switch_knob", "led": "button_cap"}
    return next(part for key, part in anchors.items() if key in skill)


def test_play_moves_every_articulated_object(spec) -> None:
    env = spec.make_env(obs_keys=["scene"])
    episodes = [ep.obs for ep in play_episodes(spec, env, episodes=2, steps=400, seed=0)]
    motion = motion_fraction(episodes, spec.tracked_objects)
    assert not any(name.startswith("block") for name in motion)  # blocks were not recorded
    for name in ("drawer", "slider", "button", "switch"):
        assert motion[name] > 0.01, motion
    assert motion["led"] > 0 and motion["bulb"] > 0


def test_motion_fraction_counts_moving_frames() -> None:
    scene = np.zeros((5, 2))
    scene[2:, 0] = [0.01, 0.02, 0.02]  # moves on transitions 1->2 and 2->3 of 4
    motion = motion_fraction([{"scene": scene}], {"a": ("scene", slice(0, 1)), "b": ("scene", slice(1, 2))})
    assert motion == {"a": 0.5, "b": 0.0}


def test_fumbled_attempts_aim_off_target_and_fail_more_often() -> None:
    """A fumble shifts every waypoint of the attempt by one vector of 2-6 cm; some such attempts miss."""
    from diwa.envs.play import PlayAgent, _offset_phases

    env = PlayTableEnv()
    env.reset(seed=5, options={"skill": "turn_on_led"})
    expert = make_expert("turn_on_led", env, np.random.default_rng(0), 0.0)
    shifted = _offset_phases(expert.phases, np.random.default_rng(1), (0.02, 0.06))
    shifts = np.stack([s.target - p.target for s, p in zip(shifted, expert.phases)])
    np.testing.assert_allclose(shifts, np.repeat(shifts[:1], len(shifts), 0))  # one vector for the attempt
    assert 0.02 <= np.linalg.norm(shifts[0]) <= 0.06
    outcomes = []
    for i in range(10):
        env.reset(seed=100 + i, options={"skill": "turn_on_led"})
        rng = np.random.default_rng(i)
        attempt = make_expert("turn_on_led", env, rng, 0.1)
        attempt.phases = _offset_phases(attempt.phases, rng, (0.02, 0.06))
        outcomes.append(any(env.step(attempt.act(env))[4].get("success", False) for _ in range(90)))
    assert 0 < sum(outcomes) < 10  # near misses and lucky hits
    _assert_every_attempt_tagged("(fumbled)", fumble_prob=1.0)
    with pytest.raises(ValueError, match="fumble_prob"):
        PlayAgent(np.random.default_rng(0), fumble_prob=1.5)


def _assert_every_attempt_tagged(tag: str, **option: float) -> None:
    """With `option` at 1, every skill attempt that is not abandoned carries `tag` in the agent's segment log."""
    from diwa.envs.play import PlayAgent

    env, agent = PlayTableEnv(), PlayAgent(np.random.default_rng(0), **option)
    env.reset(seed=0)
    for _ in range(300):
        env.step(agent.act(env))
    skills = [s for s in agent.segments if s not in ("block", "free") and "abandoned" not in s]
    assert skills and all(s.endswith(tag) for s in skills)


def _play(agent, env: PlayTableEnv, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Run a play agent from a seeded reset: its actions (T, 7) and the palm roll and pitch after each (T, 2)."""
    env.reset(seed=seed)
    actions, rpy = [], []
    for _ in range(steps):
        actions.append(agent.act(env))
        env.step(actions[-1])
        rpy.append(env.proprio()[3:5])
    return np.array(actions), np.array(rpy)


def _assert_off_draws_nothing(**off: float) -> None:
    """An option at 0 makes no random draw: the agent acts exactly like one built without it."""
    from diwa.envs.play import PlayAgent

    env = PlayTableEnv()
    reference, same = PlayAgent(np.random.default_rng(3)), PlayAgent(np.random.default_rng(3), **off)
    env.reset(seed=1)
    for _ in range(50):
        action = reference.act(env)
        np.testing.assert_array_equal(action, same.act(env))
        env.step(action)


def test_tilted_play_segments_hold_the_palm_off_level() -> None:
    """tilt_prob 1: every segment holds a random roll and pitch; tilt_prob 0 makes no random draw for it."""
    from diwa.envs.play import PlayAgent

    env = PlayTableEnv()
    rolls = {}
    for prob in (0.0, 1.0):
        agent = PlayAgent(np.random.default_rng(0), tilt_prob=prob, tilt_max=0.5)
        rolls[prob] = np.abs(_play(agent, env, seed=0, steps=200)[1]).max(0)
        assert agent.segments and all(s.endswith("(tilted)") for s in agent.segments) == (prob == 1.0)
    assert rolls[0.0].max() < 0.1 and rolls[1.0].max() > 0.2 and rolls[1.0].max() <= 0.55
    _assert_off_draws_nothing(tilt_prob=0.0)
    with pytest.raises(ValueError, match="tilt_prob"):
        PlayAgent(np.random.default_rng(0), tilt_prob=-0.1)


def test_jittered_play_segments_shake_every_action_dimension() -> None:
    """jitter_prob 1: every action gets N(0, jitter_std^2) on all dims (clipped); jitter_prob 0 draws nothing for it."""
    from diwa.envs.play import PlayAgent

    env = PlayTableEnv()
    grippers = {}
    for prob in (0.0, 1.0):
        agent = PlayAgent(np.random.default_rng(5), jitter_prob=prob, jitter_std=0.4)
        actions, _ = _play(agent, env, seed=2, steps=60)
        assert np.abs(actions).max() <= 1.0
        grippers[prob] = len(np.unique(actions[:, 6]))
        assert agent.segments and all(s.endswith("(jittered)") for s in agent.segments) == (prob == 1.0)
    assert grippers[0.0] <= 3 < 30 < grippers[1.0]  # the scripted gripper command takes a few values; jitter shakes it
    _assert_off_draws_nothing(jitter_prob=0.0)
    with pytest.raises(ValueError, match="jitter_std"):
        PlayAgent(np.random.default_rng(0), jitter_std=-1.0)

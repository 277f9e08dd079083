"""Mode labels: demos record the strategy their expert drew, the recogniser names it from the observations, and the
mode-coverage metric adds up."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest

from diwa.data.collect import demo_episodes, episode_rng, record_episode
from diwa.data.hdf5 import Episode, EpisodeReader, EpisodeWriter
from diwa.envs import get_env_spec
from diwa.envs.skills import SKILLS
from diwa.evaluation.modes import (BETWEEN, INF, RULES, ModeRule, fixture_track, mode_coverage, recognise_mode,
                                   recogniser_accuracy, rollout_modes)
from stages.evaluate import demo_mode_labels

SEED = 7000  # test episodes: apart from the rules' design seeds (9000), evaluation (1000+) and validation (5000+)
PER_STRATEGY = 4  # successful expert episodes of each strategy per skill
OBS_KEYS = ("proprio", "scene")


@pytest.fixture(scope="module")
def spec():
    return get_env_spec("playtable")


@pytest.fixture(scope="module")
def expert_episodes(spec) -> dict[str, list[Episode]]:
    """Per skill, fresh successful expert episodes (as collect_demos records them) until each strategy has
    PER_STRATEGY."""
    env = spec.make_env(obs_keys=OBS_KEYS)
    out: dict[str, list[Episode]] = {}
    for skill in SKILLS:
        episodes: list[Episode] = []
        for i in range(40):
            counts = Counter(e.strategy for e in episodes)
            if all(counts[m] >= PER_STRATEGY for m in RULES[skill].modes):
                break
            reset_seed, rng = episode_rng(SEED, f"test-modes/{skill}", i)
            episode, ok = record_episode(env, lambda e: spec.make_expert(skill, e, rng, 0.1), seed=reset_seed,
                                         max_steps=72, options={"skill": skill}, post_success_steps=5)
            if ok and counts[episode.strategy] < PER_STRATEGY:
                episodes.append(episode)
        out[skill] = episodes
    return out


def test_the_recogniser_names_the_strategy_each_fresh_expert_drew(expert_episodes) -> None:
    for skill, episodes in expert_episodes.items():
        assert sorted(Counter(e.strategy for e in episodes).values()) == [PER_STRATEGY] * 2, skill
    accuracy = {skill: recogniser_accuracy(skill, [e.obs for e in episodes], [e.strategy for e in episodes])
                for skill, episodes in expert_episodes.items()}
    # Measured with bench.probes.modes on 40 fresh expert episodes per skill (seeds 5000+): 1.00 for seven skills,
    # 0.975 for close_drawer (one push_handle expert's fingers slid over the bar onto the panel). These seeds give
    # 1.00 throughout; one miss per skill in 8 is allowed should the physics shift slightly, none overall beyond 2.
    assert min(accuracy.values()) >= 7 / 8, accuracy
    assert np.mean(list(accuracy.values())) >= 1 - 2 / 64, accuracy


def test_a_switch_episode_with_the_palm_turned_halfway_is_between(expert_episodes) -> None:
    skill = "turn_on_lightbulb"
    episode = next(e for e in expert_episodes[skill] if e.strategy == "grasp_across")
    obs = {k: v.copy() for k, v in episode.obs.items()}
    obs["proprio"][:, 5] = np.pi / 4  # yaw halfway between square to the knob and across it
    assert recognise_mode(skill, obs) == BETWEEN
    obs["proprio"][:, 5] = -np.pi / 2  # across the other way round: the same grasp for a parallel gripper
    assert recognise_mode(skill, obs) == "grasp_across"
    assert rollout_modes(skill, [episode.obs, obs], [False, True]) == ["grasp_across"]  # successful ones only
    still = {k: np.repeat(v[:1], len(v), 0) for k, v in episode.obs.items()}  # the knob never moves: no contact
    assert recognise_mode(skill, still) == BETWEEN


def test_fixture_tracks_follow_the_joints(spec) -> None:
    env = spec.make_env(obs_keys=OBS_KEYS)
    for i, skill in enumerate(SKILLS):
        obs, _ = env.reset(seed=i, options={"skill": skill})
        positions = env.unwrapped.object_positions()
        for geom in ("drawer_handle", "drawer_front", "slider_handle", "switch_knob", "button_cap"):
            np.testing.assert_allclose(fixture_track(geom, obs["scene"][None].astype(np.float64))[0], positions[geom],
                                       atol=1e-6, err_msg=geom)


def test_a_rule_labels_the_box_that_holds_the_features_and_between_elsewhere() -> None:
    rule = ModeRule((lambda p, s: p[0, 0], lambda p, s: p[0, 1]),
                    {"a": ((-INF, 0.0), (0.0, 1.0)), "b": ((1.0, 2.0), (0.5, INF))})
    assert rule.modes == ("a", "b")
    assert rule.label((-3.0, 1.0)) == "a" and rule.label((2.0, 9.0)) == "b"
    assert rule.label((0.5, 0.7)) == BETWEEN  # first feature in the gap
    assert rule.label((-1.0, 2.0)) == BETWEEN  # second feature outside a's band
    assert rule.label((None, 0.5)) == BETWEEN and rule.label((float("nan"), 0.5)) == BETWEEN


def test_mode_coverage_counts_shares_by_hand() -> None:
    modes = ("grasp", "hook")
    out = mode_coverage(modes, ["grasp", "hook", "grasp", BETWEEN, "grasp"], ["hook", "grasp", "hook", None, "hook"],
                        accuracy=0.9)
    assert out["demo_share"] == {"grasp": 1 / 4, "hook": 3 / 4}  # the unlabelled demo is left out
    assert out["rollout_share"] == {"grasp": 3 / 5, "hook": 1 / 5}
    assert out["between"] == 1 / 5 and out["rollout_counts"] == {"grasp": 3, "hook": 1, BETWEEN: 1}
    assert (out["rollouts"], out["demos_labelled"], out["accuracy"], out["modes"]) == (5, 4, 0.9, ["grasp", "hook"])
    empty = mode_coverage(modes, [], [None, None], accuracy=None)
    assert empty["demo_share"] == {"grasp": None, "hook": None} and empty["between"] is None
    assert empty["rollout_share"] == {"grasp": None, "hook": None} and empty["rollouts"] == 0


def _write(path: Path, episodes: list[Episode], skill: str) -> None:
    with EpisodeWriter(path, kind="demos", env_name="playtable", skill=skill) as writer:
        for episode in episodes:
            writer.add(episode)


def test_demos_record_the_strategy_and_files_without_it_still_read(spec, tmp_path: Path) -> None:
    skill = "turn_on_led"
    env = spec.make_env(obs_keys=OBS_KEYS)
    episodes = list(demo_episodes(spec, env, skill, episodes=4, max_steps=72, seed=3, noise=0.1,
                                  post_success_steps=5))
    drawn = [e.strategy for e in episodes]
    assert set(drawn) <= set(RULES[skill].modes) and None not in drawn
    path = tmp_path / "demos.hdf5"
    _write(path, episodes, skill)
    with EpisodeReader(path, kind="demos", skill=skill) as demos:
        assert demos.strategies() == drawn and demos.episode(1).strategy == drawn[1]
    labels, accuracy = demo_mode_labels(path, "playtable", skill, list(OBS_KEYS))
    assert labels == drawn and accuracy == 1.0
    assert demo_mode_labels(path, "other_env", skill, list(OBS_KEYS)) is None
    assert demo_mode_labels(path, "playtable", skill, ["proprio"]) is None  # rollouts without the scene

    with h5py.File(path, "a") as f:  # as files written before strategies were recorded
        for group in f["data"].values():
            del group.attrs["strategy"]
    with EpisodeReader(path, kind="demos", skill=skill) as demos:
        assert demos.strategies() == [None] * 4
        old = demos.episode(0)
    assert old.strategy is None and np.array_equal(old.actions, episodes[0].actions)
    assert demo_mode_labels(path, "playtable", skill, list(OBS_KEYS)) == ([None] * 4, None)

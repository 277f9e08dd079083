"""CALVIN-style chains: feasibility, the sampler, the chain rollout (scripted experts, a still policy), the metric."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diwa.config import WorldModelConfig
from diwa.envs.experts import make_expert
from diwa.envs.layout import SCENE_DIM, SCENE_INDEX
from diwa.envs.playtable import PlayTableEnv
from diwa.envs.skills import SKILLS
from diwa.language.chains import (EFFECTS, JOINT_RANGES, Moved, chain_summary, feasible, predict, rollout_chains,
                                  sample_chain, sample_chains, scene_belief)
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import build_world_model

NAMES = list(SKILLS)


def _scene(**values: float) -> np.ndarray:
    scene = np.zeros(SCENE_DIM)
    for name, v in values.items():
        scene[SCENE_INDEX[name]] = v
    return scene


def test_effects_match_the_oracles_and_the_joint_ranges():
    env = PlayTableEnv(obs_keys=("scene",))
    for name, effect in EFFECTS.items():
        start = _scene(drawer=0.04, slider=0.0, led=1 - getattr(effect, "to", 0.0), bulb=1 - getattr(effect, "to", 0.0))
        now = start.copy()
        i = SCENE_INDEX[effect.variable]
        if isinstance(effect, Moved):
            now[i] += effect.sign * effect.threshold * 1.001
            short = start.copy()
            short[i] += effect.sign * effect.threshold * 0.9
            assert not SKILLS[name].success(start, short), name
        else:
            now[i] = effect.to
        assert SKILLS[name].success(start, now), name
    for joint, (low, high) in JOINT_RANGES.items():
        np.testing.assert_allclose(env.model.joint(joint).range, [low, high])
    env.close()


def test_feasibility_on_hand_made_scenes():
    open_ = scene_belief(_scene(drawer=0.15, slider=0.11, led=1.0, bulb=0.0))
    assert not feasible("open_drawer", open_) and feasible("close_drawer", open_)
    assert not feasible("move_slider_right", open_) and feasible("move_slider_left", open_)
    assert not feasible("turn_on_led", open_) and feasible("turn_off_led", open_)
    assert feasible("turn_on_lightbulb", open_) and not feasible("turn_off_lightbulb", open_)
    middle = scene_belief(_scene(drawer=0.08))  # 0.08 of room either way, less the margin: neither
    assert not feasible("open_drawer", middle) and not feasible("close_drawer", middle)
    with pytest.raises(KeyError, match="no chain effect"):
        feasible("fly", middle)


def test_the_prediction_makes_the_reverse_feasible_and_the_repeat_not():
    closed = scene_belief(_scene(drawer=0.02, slider=-0.05))
    assert feasible("open_drawer", closed) and not feasible("close_drawer", closed)
    after = predict("open_drawer", closed)
    assert after["drawer"] == pytest.approx((0.10, 0.16))  # at least the threshold, up to the stop
    assert feasible("close_drawer", after) and not feasible("open_drawer", after)
    right = predict("move_slider_right", closed)
    assert right["slider"] == pytest.approx((0.05, 0.12)) and feasible("move_slider_left", right)
    on = predict("turn_on_led", closed)
    assert on["led"] == (1.0, 1.0) and feasible("turn_off_led", on) and not feasible("turn_on_led", on)


def test_sampled_chains_are_feasible_in_order_and_deterministic():
    scene = _scene(drawer=0.0, slider=0.0, led=0.0, bulb=0.0)
    for seed in range(30):
        chain = sample_chain(scene, NAMES, 5, np.random.default_rng(seed))
        assert chain == sample_chain(scene, NAMES, 5, np.random.default_rng(seed))
        assert len(chain) == 5 and all(a != b for a, b in zip(chain, chain[1:]))
        belief = scene_belief(scene)
        for skill in chain:
            assert feasible(skill, belief)
            belief = predict(skill, belief)
    with pytest.raises(ValueError, match="no chain of 1"):
        sample_chain(_scene(drawer=0.16), ["open_drawer"], 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no chain of 2"):  # open_drawer is feasible, but nothing can follow it
        sample_chain(_scene(drawer=0.02, led=1.0), ["open_drawer", "turn_on_led"], 2, np.random.default_rng(0))
    env = PlayTableEnv(obs_keys=("proprio", "scene"))
    chains = sample_chains(env, 8000, 2, NAMES, 5)
    again = sample_chains(env, 8000, 2, NAMES, 5)
    assert [c.skills for c in chains] == [c.skills for c in again] and chains[0].skills != chains[1].skills
    assert [c.seed for c in chains] == [8000, 8001]  # every skill: every scene admits a chain
    np.testing.assert_array_equal(chains[0].state, again[0].state)
    few = sample_chains(env, 8000, 3, ["open_drawer", "turn_on_led"], 2)  # some scenes admit none: skipped
    assert len(few) == 3 and all(sorted(c.skills) == ["open_drawer", "turn_on_led"] for c in few)
    with pytest.raises(ValueError, match="admit a chain"):
        sample_chains(env, 8000, 1, ["open_drawer"], 2, max_tries=3)
    env.close()


def test_chain_summary_arithmetic():
    s = chain_summary([0, 5, 2, 1], 5)
    assert s["average_length"] == 2.0 and s["chains"] == 4
    assert [p["success_rate"] for p in s["positions"]] == [0.75, 0.5, 0.25, 0.25, 0.25]
    assert [p["successes"] for p in s["positions"]] == [3, 2, 1, 1, 1]
    assert s["positions"][0]["ci_low"] < 0.75 < s["positions"][0]["ci_high"]
    assert math.isclose(s["positions"][1]["ci_low"], 1 - s["positions"][1]["ci_high"])  # 2 of 4: symmetric
    with pytest.raises(ValueError, match="chain lengths"):
        chain_summary([6], 5)


@pytest.fixture(scope="module")
def featurizer() -> Featurizer:
    cfg = WorldModelConfig(deter=8, stoch=2, classes=2, hidden=16)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = build_world_model({"proprio": (8,), "scene": (6,)}, 7, cfg)
    return Featurizer(model)


def test_scripted_experts_complete_chains_and_a_still_policy_completes_none(featurizer, one_thread):
    envs = [PlayTableEnv(obs_keys=("proprio", "scene")) for _ in range(2)]
    chains = sample_chains(envs[0], 8000, 3, NAMES, 2)
    calls = []

    def experts(alive, k):  # each live env's scripted expert of its chain's subtask k, from the reset scene
        calls.append((list(alive), k))
        bots = {c: make_expert(chains[c].skills[k], envs[c % 2], np.random.default_rng(c), noise=0.0) for c in alive}
        return lambda cond: np.stack([bots[c].act(envs[c % 2]) for c in alive])[:, None].astype(np.float32)

    lengths = rollout_chains(envs, experts, featurizer, chains, max_steps=150, execute=1)
    assert lengths == [2, 2, 2], [c.skills for c in chains]
    assert calls == [([0, 1], 0), ([0, 1], 1), ([2], 0), ([2], 1)]  # len(envs) chains at a time, subtask by subtask
    still = rollout_chains(envs, lambda alive, k: lambda cond: np.zeros((len(cond), 4, 7), np.float32),
                           featurizer, chains, max_steps=8, execute=4)
    assert still == [0, 0, 0]
    for env in envs:
        env.close()


def test_the_report_tables_and_plots_the_chains(tmp_path):
    from stages.common import save_figure
    from stages.report_language import _chains_plot, chain_lines

    chains = {split: chain_summary(lengths, 3)
              for split, lengths in (("heldout", [0, 0, 1, 1]), ("train", [3, 1, 0, 2]))}  # JSON order
    summary = {"language": {"chain_seeds": [8000, 8003], "models": {"planner": {"chains": chains}, "policy": {}}}}
    lines = chain_lines(summary)
    assert "3 instructions in a row from 4 reset scenes (seeds 8000-8003)" in lines[0]
    assert lines[2] == "| model | phrasings | average length | 1 | 2 | 3 |"
    assert lines[4].startswith("| LAD planner | training | **1.50** | 75% [") and lines[4].count("[") == 3
    assert lines[5].startswith("| LAD planner | held-out | **0.50** | 50% [") and len(lines) == 6
    save_figure(_chains_plot(summary), tmp_path / "chains.png")
    save_figure(_chains_plot({}), tmp_path / "none.png")  # no language metrics: a placeholder plot, still written
    assert (tmp_path / "chains.png").stat().st_size > 0 and (tmp_path / "none.png").stat().st_size > 0

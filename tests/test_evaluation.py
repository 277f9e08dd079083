"""Evaluation: Wilson intervals, summaries, seeded closed-loop rollouts in the real PlayTable env, strips."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diwa.config import WorldModelConfig
from diwa.envs.playtable import SCENE_INDEX, PlayTableEnv
from diwa.evaluation import EvalResult, evaluate_policy, imagination_calibration, success_summary, wilson_interval
from diwa.evaluation.rollout import rollout_strip
from diwa.evaluation.sensitivity import sensitivity_summary, with_action_noise
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import build_world_model

torch.set_num_threads(1)

SKILL = "turn_on_led"
ACTION_DIM = 7


# ---------------------------------------------------------------- statistics


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    # p = k/n, c = z^2/n with z = 1.96: centre = (p + c/2) / (1 + c), half = z sqrt(p(1-p)/n + c/(4n)) / (1 + c)
    (0, 10, 0.0, 0.27754),  # centre = half = 0.19208 / 1.38416 = 0.138771
    (10, 10, 0.72246, 1.0),  # mirror image of 0/10
    (5, 10, 0.23659, 0.76341),  # centre 0.5, half = 1.96 * sqrt(0.034604) / 1.38416 = 0.26341
    (16, 50, 0.20758, 0.45811),  # centre = 0.358416 / 1.076832 = 0.332843, half = 0.134887 / 1.076832 = 0.125263
])
def test_wilson_interval_known_values(k: int, n: int, low: float, high: float) -> None:
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=2e-5) and hi == pytest.approx(high, abs=2e-5)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_narrows_with_trials_and_rejects_bad_input() -> None:
    assert np.diff(wilson_interval(50, 100)) < np.diff(wilson_interval(5, 10))
    wide = wilson_interval(5, 10, z=2.576)  # 99%
    assert wide[0] < wilson_interval(5, 10)[0] and wide[1] > wilson_interval(5, 10)[1]
    with pytest.raises(ValueError, match="trials"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(-1, 10)


def test_imagination_calibration_separates_faithful_from_blind_imagination() -> None:
    real = [True, True, False, False]
    faithful = np.array([[1, 1, 0, 0], [1, 0, 0, 0]], dtype=bool)  # (R=2, N=4)
    out = imagination_calibration(real, faithful)
    assert out["imagined_success_rate"] == pytest.approx(3 / 8) and out["real_success_rate"] == 0.5
    assert out["given_real_success"] == pytest.approx(0.75) and out["given_real_failure"] == 0.0
    assert out["correlation"] > 0.8 and out["repeats"] == 2
    blind = imagination_calibration(real, np.ones((2, 4), dtype=bool))  # always success: no information
    assert blind["given_real_success"] == blind["given_real_failure"] == 1.0 and blind["correlation"] is None
    assert imagination_calibration([True], np.ones((1, 1)))["given_real_failure"] is None
    with pytest.raises(ValueError, match="repeats"):
        imagination_calibration(real, np.ones((2, 3)))


def test_success_summary_fields() -> None:
    summary = success_summary([True, False, True, False], [10, 72, 20, 72])
    low, high = wilson_interval(2, 4)
    assert summary == {"success_rate": 0.5, "ci_low": low, "ci_high": high, "episodes": 4, "successes": 2,
                       "mean_length": 43.5, "mean_success_length": 15.0}
    none = success_summary([False, False], [72, 72])
    assert none["success_rate"] == 0.0 and none["ci_low"] == 0.0 and math.isnan(none["mean_success_length"])
    result = EvalResult(seeds=[0, 1], successes=[False, False], lengths=[72, 72])
    assert result.summary()["episodes"] == 2 and result.summary()["mean_length"] == 72.0


# ---------------------------------------------------------------- rollouts in the real env


@pytest.fixture(scope="module")
def featurizer() -> Featurizer:
    """An untrained, tiny world model: its features are a deterministic function of the observations."""
    cfg = WorldModelConfig(deter=8, stoch=2, classes=2, hidden=16)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = build_world_model({"proprio": (8,), "scene": (6,)}, ACTION_DIM, cfg)
    return Featurizer(model)


def _envs(n: int) -> list[PlayTableEnv]:
    return [PlayTableEnv(obs_keys=("proprio", "scene"), skill=SKILL) for _ in range(n)]


class Recorder:
    """An `act` that records every condition it gets and returns chunks from `policy`."""

    def __init__(self, policy, chunk: int = 4) -> None:
        self.policy, self.chunk, self.conds = policy, chunk, []

    def __call__(self, cond: np.ndarray) -> np.ndarray:
        self.conds.append(cond.copy())
        return self.policy(len(cond), self.chunk)


def _zeros(b: int, chunk: int) -> np.ndarray:
    return np.zeros((b, chunk, ACTION_DIM), np.float32)


def _random(seed: int):
    rng = np.random.default_rng(seed)
    return lambda b, chunk: rng.uniform(-1, 1, (b, chunk, ACTION_DIM)).astype(np.float32)


def test_zero_actions_never_turn_on_the_led(featurizer: Featurizer) -> None:
    result = evaluate_policy(_envs(3), Recorder(_zeros), featurizer, skill=SKILL, start_seeds=range(5),
                             max_steps=8, execute=4)
    assert result.seeds == [0, 1, 2, 3, 4]
    assert result.successes == [False] * 5 and result.lengths == [8] * 5 and result.frames == []
    assert result.summary()["success_rate"] == 0.0


def test_batches_seeds_calls_and_condition_shapes(featurizer: Featurizer) -> None:
    envs = _envs(2)
    act = Recorder(_zeros, chunk=4)
    batches, env_steps = [], []

    def on_batch(n: int) -> None:
        batches.append(n)
        env_steps.append([env._steps for env in envs[:n]])

    seeds = [7, 3, 11]
    result = evaluate_policy(envs, act, featurizer, skill=SKILL, start_seeds=seeds, max_steps=7, execute=3,
                             obs_horizon=2, on_batch=on_batch)
    assert result.seeds == seeds and len(result.successes) == len(result.lengths) == 3
    assert batches == [2, 1]  # num_envs episodes at a time, the rest in a smaller batch
    assert env_steps == [[7, 7], [7]]  # every episode ran the full step budget
    # ceil(7 / 3) = 3 decisions per batch, each on (B, To, D) features
    assert [c.shape for c in act.conds] == [(2, 2, featurizer.feat_dim)] * 3 + [(1, 2, featurizer.feat_dim)] * 3
    first = act.conds[0]
    np.testing.assert_array_equal(first[:, 0], first[:, 1])  # the start is padded by repetition
    np.testing.assert_array_equal(np.stack(result.start_features[:2]), first[:, 0])  # kept for imagination
    assert len(result.start_features) == 3
    assert [a.shape for a in result.actions] == [(7, ACTION_DIM)] * 3  # what each episode executed, for replay
    assert not np.array_equal(act.conds[1][:, 0], act.conds[1][:, 1])  # then the horizon slides
    with pytest.raises(ValueError, match="at least one env"):
        evaluate_policy([], act, featurizer, skill=SKILL, start_seeds=seeds, max_steps=7, execute=3)


def test_same_seeds_same_starts_and_results(featurizer: Featurizer) -> None:
    def run(policy) -> tuple[EvalResult, Recorder]:
        act = Recorder(policy)
        kwargs = {"skill": SKILL, "start_seeds": [0, 1, 2, 3], "max_steps": 8, "execute": 4}
        return evaluate_policy(_envs(2), act, featurizer, **kwargs), act

    (res_a, act_a), (res_b, act_b) = run(_random(0)), run(_random(0))
    (res_zero, act_zero) = run(_zeros)
    assert res_a == res_b
    np.testing.assert_array_equal(np.stack(res_a.start_features), np.stack(res_zero.start_features))  # same starts
    assert len(act_a.conds) == len(act_b.conds) == 4
    for ca, cb in zip(act_a.conds, act_b.conds):
        np.testing.assert_array_equal(ca, cb)  # identical closed loops, step by step
    # a different policy sees the same start states (first decision of each batch), then diverges
    for i in (0, 2):
        np.testing.assert_array_equal(act_a.conds[i], act_zero.conds[i])
    assert not np.array_equal(act_a.conds[1], act_zero.conds[1])
    # the start states themselves: fixed by the seed, different across seeds, precondition met
    env_a, env_b = _envs(2)
    for seed in (0, 1):
        obs_a, _ = env_a.reset(seed=seed, options={"skill": SKILL})
        obs_b, _ = env_b.reset(seed=seed, options={"skill": SKILL})
        np.testing.assert_array_equal(obs_a["scene"], obs_b["scene"])
        np.testing.assert_array_equal(obs_a["proprio"], obs_b["proprio"])
        assert obs_a["scene"][SCENE_INDEX["led"]] == 0.0
    assert not np.array_equal(env_a.reset(seed=0)[0]["proprio"], env_a.reset(seed=1)[0]["proprio"])


def test_success_is_detected_and_ends_the_episode(featurizer: Featurizer) -> None:
    envs = _envs(2)

    def press(cond: np.ndarray) -> np.ndarray:
        """Privileged scripted press (reads the envs directly): hover over the button, then push down."""
        out = np.zeros((len(cond), 1, ACTION_DIM), np.float32)
        for i, env in enumerate(envs[:len(cond)]):
            ee, button = env.ee_position(), env.object_positions()["button_cap"]
            above = np.linalg.norm(button[:2] - ee[:2]) <= 0.01
            target = np.array([button[0], button[1], 0.0 if above else 0.1])
            out[i, 0, :3] = np.clip((target - ee) / 0.02, -1, 1)
            out[i, 0, 6] = -1
        return out

    result = evaluate_policy(envs, press, featurizer, skill=SKILL, start_seeds=[0, 1], max_steps=40, execute=1)
    assert result.successes == [True, True]
    assert all(0 < n < 40 for n in result.lengths)
    for env, length in zip(envs, result.lengths):
        assert env._steps == length  # not stepped after its success
        assert env.scene_state()[SCENE_INDEX["led"]] == 1.0
    assert result.summary()["success_rate"] == 1.0
    assert result.summary()["mean_success_length"] == sum(result.lengths) / 2
    for feats, actions, start, length in zip(result.features, result.actions, result.start_features, result.lengths):
        assert feats.shape == (length + 1, featurizer.feat_dim) and len(actions) == length  # start + every frame
        np.testing.assert_array_equal(feats[0], start)


def test_rollout_strip_shape() -> None:
    frames = np.arange(10, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 5, 3), np.uint8)  # (T, H, W, 3)
    strip = rollout_strip(frames, columns=8)
    assert strip.shape == (4, 8 * 5, 3) and strip.dtype == np.uint8
    picked = strip[0, ::5, 0]
    assert picked[0] == 0 and picked[-1] == 9 and (np.diff(picked.astype(int)) > 0).all()
    assert rollout_strip(frames[:3], columns=8).shape == (4, 3 * 5, 3)  # fewer frames than columns


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer", "gaussian"])
def test_each_backbone_trains_then_acts_in_the_simulator(backbone: str) -> None:
    """Tiny scale: behaviour cloning of random chunks, then closed-loop episodes in PlayTable."""
    from diwa.config import PolicyConfig
    from diwa.policy import build_policy, train_policy

    torch.manual_seed(0)
    model = build_world_model({"proprio": (8,), "scene": (6,)}, 7, WorldModelConfig(deter=8, stoch=2, classes=2,
                                                                                      hidden=16))
    featurizer = Featurizer(model)
    cfg = PolicyConfig(backbone=backbone, hidden=[16, 16], denoising_steps=4, chunk=2, execute=2, epochs=2, batch=16,
                       ema_start_epoch=1, unet_dims=[8, 16], transformer_dim=16, transformer_heads=2,
                       transformer_layers=1, time_dim=8)
    rng = np.random.default_rng(0)
    cond = rng.normal(size=(64, 1, featurizer.feat_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(64, 2, 7)).astype(np.float32)
    policy = build_policy(cfg, featurizer.feat_dim, 7, seed=0)
    summary = train_policy(policy, cond, actions, cfg, seed=0)
    assert summary["epochs"] == 2 and np.isfinite(summary["final_loss"])
    envs = [PlayTableEnv(obs_keys=("proprio", "scene")) for _ in range(2)]
    result = evaluate_policy(envs, policy.act, featurizer, skill="open_drawer", start_seeds=[0, 1, 2], max_steps=6,
                             execute=cfg.execute)
    # a policy cloned from random chunks cannot open the drawer in 6 steps: every episode runs its full budget
    assert result.seeds == [0, 1, 2] and result.successes == [False] * 3 and result.lengths == [6] * 3
    assert [a.shape for a in result.actions] == [(6, 7)] * 3 and all(np.abs(a).max() <= 1 for a in result.actions)


def test_action_noise_perturbs_every_action_within_the_bounds() -> None:
    base = lambda cond: torch.zeros(len(cond), 4, 3)  # noqa: E731
    noisy = with_action_noise(base, 0.2, low=-0.5, high=np.array([0.5, 0.5, 0.1]))
    torch.manual_seed(0)
    chunk = noisy(torch.zeros(2000, 1, 5))
    assert chunk.shape == (2000, 4, 3)
    assert chunk.std((0, 1))[:2].tolist() == pytest.approx([0.2, 0.2], rel=0.05)  # unclipped dims keep the noise
    assert chunk.min() >= -0.5 and chunk[..., 2].max() <= 0.1  # clipped to the action bounds


def test_sensitivity_compares_imagined_drop_with_real_drop() -> None:
    seen = sensitivity_summary(base_real=0.8, base_imagined=0.9, real=0.4, imagined=0.8)
    assert seen["real_drop"] == pytest.approx(0.4) and seen["imagined_drop"] == pytest.approx(0.1)
    assert seen["drop_ratio"] == pytest.approx(0.25)  # imagination saw a quarter of the real loss
    assert sensitivity_summary(0.5, 0.9, 0.6, 0.9)["drop_ratio"] is None  # no real drop: no ratio


# ---------------------------------------------------------------- branching: what a different action does


def _random_chunks(cond: torch.Tensor) -> torch.Tensor:
    """A policy that samples from torch's RNG, as a diffusion policy does: (B, To, D) -> (B, 4, A)."""
    return torch.rand(cond.shape[0], 4, ACTION_DIM) * 2 - 1


def _reward(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    return torch.sigmoid(feats.sum(-1) - starts.sum(-1))  # (B,)


def test_unperturbed_branches_are_identical_and_perturbed_ones_diverge(featurizer: Featurizer) -> None:
    """Noise 0: restoring the simulator and sharing the sampling noise make both branches the same, real and
    imagined; with noise the arm ends up elsewhere for real at every decision."""
    from diwa.evaluation.branching import branch_episodes

    env = PlayTableEnv(obs_keys=("proprio", "scene"), skill=SKILL)
    same = branch_episodes(env, _random_chunks, featurizer, _reward, skill=SKILL, start_seeds=[0, 1], noise=0.0,
                           follow_chunks=1, max_steps=8, execute=4, obs_horizon=1)
    assert set(same.real) == {"proprio", "scene"} and len(same.real["proprio"]) == 4  # 2 episodes x 2 decisions
    for key in same.real:
        np.testing.assert_array_equal(same.real[key], 0.0)
        np.testing.assert_array_equal(same.imagined[key], 0.0)
    assert (same.real_success[:, 0] == same.real_success[:, 1]).all()
    assert (same.imagined_success[:, 0] == same.imagined_success[:, 1]).all()
    apart = branch_episodes(env, _random_chunks, featurizer, _reward, skill=SKILL, start_seeds=[0, 1], noise=0.5,
                            follow_chunks=1, max_steps=8, execute=4, obs_horizon=1)
    assert (apart.real["proprio"] > 1e-3).all() and (apart.imagined["proprio"] > 0).any()


def test_branch_summary_correlates_divergences_and_conditions_flips() -> None:
    from diwa.evaluation.branching import Branches, branch_summary

    real = np.array([0.0, 0.1, 0.2, 0.3])
    branches = Branches(real={"scene": real}, imagined={"scene": 2 * real + 1},
                        real_success=np.array([[1, 1], [1, 0], [0, 1], [0, 0]], bool),
                        imagined_success=np.array([[1, 0], [1, 1], [0, 1], [0, 0]], bool))
    summary = branch_summary(branches)
    assert summary["points"] == 4 and summary["real_flips"] == 2
    assert summary["by_key"]["scene"] == pytest.approx({"real": 0.15, "imagined": 1.3, "correlation": 1.0})
    assert summary["imagined_flip_given_real_flip"] == 0.5 and summary["imagined_flip_given_no_real_flip"] == 0.5
    flat = branch_summary(Branches({"scene": np.zeros(3)}, {"scene": np.ones(3)}, np.zeros((3, 2), bool),
                                   np.zeros((3, 2), bool)))
    assert flat["by_key"]["scene"]["correlation"] is None and flat["imagined_flip_given_real_flip"] is None


def test_branching_needs_an_env_that_restores_its_state(featurizer: Featurizer) -> None:
    from diwa.evaluation.branching import branch_episodes, supports_branching

    class Stateless:
        action_space = None

    assert supports_branching(PlayTableEnv()) and not supports_branching(Stateless())
    with pytest.raises(TypeError, match="get_state"):
        branch_episodes(Stateless(), _random_chunks, featurizer, _reward, skill=SKILL, start_seeds=[0], noise=0.3,
                        follow_chunks=1, max_steps=8, execute=4, obs_horizon=1)

"""The imagination package: one protocol for every env batch, and build_imagination as fine-tuning and evaluation use it."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from diwa.config import ClassifierConfig, ImaginationConfig, WorldModelConfig
from diwa.errors import ConfigError
from diwa.imagination import (DreamEnv, Imagination, ImaginedEnv, StateDreamEnv, build_imagination,
                              imagined_successes, state_imagined_successes)
from diwa.reward import build_classifier, classifier_checkpoint
from diwa.world_model.dynamics import ChunkDynamics, dynamics_checkpoint
from diwa.world_model.train import build_world_model

torch.set_num_threads(1)
ACTION_DIM, CHUNK = 2, 2
TINY_WM = WorldModelConfig(deter=8, stoch=2, classes=2, hidden=16)


def _success(start, now) -> bool:  # the skill's oracle: scene dim 0 rose by 0.5
    return bool(now[0] - start[0] > 0.5)


@pytest.fixture()
def parts(tmp_path: Path) -> dict:
    """A tiny world model on (proprio 3, scene 2), a saved classifier and a saved dynamics MLP."""
    torch.manual_seed(0)
    model = build_world_model({"proprio": (3,), "scene": (2,)}, ACTION_DIM, TINY_WM)
    cfg = ClassifierConfig(embed=[8], head=[8], embed_dim=4, decoded_keys=None, condition_on_start=False)
    classifier = build_classifier(model.rssm.feat_dim, cfg)
    torch.save(classifier_checkpoint(classifier, cfg, model.rssm.feat_dim), tmp_path / "reward.pt")
    dynamics = ChunkDynamics(5, CHUNK, ACTION_DIM, hidden=8, layers=1)
    torch.save(dynamics_checkpoint(dynamics, ["proprio", "scene"]), tmp_path / "dynamics.pt")
    return {"model": model, "classifier": str(tmp_path / "reward.pt"), "dynamics": str(tmp_path / "dynamics.pt"),
            "feats": model.rssm.initial(3, torch.device("cpu")).features(), "states": torch.zeros(3, 5)}


def _build(parts: dict, execute: int = CHUNK, obs_horizon: int = 1, **cfg: object):
    return build_imagination(ImaginationConfig(**cfg), parts["model"], success=_success,
                             classifier_path=parts["classifier"], dynamics_path=parts["dynamics"],
                             execute=execute, obs_horizon=obs_horizon, device="cpu",
                             success_positions=[[0.0, 0.0, 0.0]])  # the end effector of every start: in support


def _push(obs: torch.Tensor) -> torch.Tensor:
    return torch.full((len(obs), CHUNK, ACTION_DIM), 0.3)


def test_every_env_batch_satisfies_the_imagined_env_protocol(parts: dict) -> None:
    from diwa.envs.playtable import PlayTableEnv
    from diwa.rl.online import RealEnvBatch
    from diwa.world_model.featurizer import Featurizer

    state = _build(parts).env(parts["feats"], parts["states"], num_envs=2, max_episode_steps=4)
    prior = _build(parts, dynamics="rssm").env(parts["feats"], None, num_envs=2, max_episode_steps=4)
    assert isinstance(state, StateDreamEnv) and isinstance(prior, DreamEnv)
    torch.manual_seed(0)
    real_model = build_world_model({"proprio": (8,), "scene": (6,)}, 7, TINY_WM)
    real = RealEnvBatch([PlayTableEnv(obs_keys=("proprio", "scene"))], Featurizer(real_model), skill="turn_on_led",
                        max_episode_steps=4)
    for env in (state, prior, real):
        assert isinstance(env, ImaginedEnv)
    assert not isinstance(object(), ImaginedEnv)
    with pytest.raises(ValueError, match="seeded resets"):
        real.reset(torch.zeros(1, 4))


def test_the_state_imagination_is_the_state_env_with_the_classifier_and_the_configured_rule(parts: dict) -> None:
    imagination = _build(parts, success_threshold=0.3, support_radius=None)
    assert imagination.state_keys == ["proprio", "scene"] and imagination.success_threshold == 0.3
    assert imagination.state_reward is None  # the classifier reads the filtered features
    got = imagination.successes(_push, parts["feats"], parts["states"], repeats=2, max_episode_steps=6, execute=CHUNK)
    kwargs = dict(model=parts["model"], dynamics=imagination.dynamics, obs_keys=("proprio", "scene"),
                  reward_fn=imagination.reward_fn, success_threshold=0.3)
    want = state_imagined_successes(kwargs, _push, parts["feats"], parts["states"], repeats=2, max_episode_steps=6,
                                    execute=CHUNK)
    assert got.shape == (2, 3) and torch.equal(got, want)


def test_the_rssm_imagination_rolls_the_prior_and_has_no_state(parts: dict) -> None:
    built = _build(parts, dynamics="rssm", success_frames=2)
    assert built.dynamics is None and built.state_keys is None and built.success_frames == 2

    def every_other(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:  # 1 on odd rows of (B*k, D)
        return (torch.arange(len(feats)) % 2 == 1).float()

    outcomes = {}
    for frames in (1, 2):  # k = 1: envs 1, 3, ... succeed at once; k = 2: the weakest of each pair is 0
        imagination = Imagination(parts["model"], None, ("proprio", "scene"), every_other, None, 0.5, frames)
        outcomes[frames] = imagination.successes(_push, parts["feats"], None, repeats=1, max_episode_steps=6,
                                                 execute=CHUNK)
        want = imagined_successes(parts["model"], every_other, _push, parts["feats"], repeats=1,
                                  max_episode_steps=6, execute=CHUNK, success_frames=frames)
        assert torch.equal(outcomes[frames], want)
    assert outcomes[1].tolist() == [[False, True, False]] and outcomes[2].tolist() == [[False, False, False]]


def test_the_decoded_oracle_with_state_dynamics_reads_the_imagined_scene(parts: dict) -> None:
    imagination = _build(parts, reward="decoded_oracle")
    assert imagination.reward_fn is None
    start = torch.zeros(2, 5)
    moved = start.clone()
    moved[:, 3] = torch.tensor([0.6, 0.4])  # scene dim 0: past the oracle's 0.5 only in the first
    assert imagination.state_reward(moved, start).tolist() == [1.0, 0.0]


def test_build_imagination_rejects_what_the_state_dynamics_cannot_imagine(parts: dict) -> None:
    with pytest.raises(ConfigError, match="predicts chunks of 2 actions, the policy executes 4"):
        _build(parts, execute=4)
    with pytest.raises(ConfigError, match="supports imagination.success_frames 1"):
        _build(parts, success_frames=2)
    other = ChunkDynamics(3, CHUNK, ACTION_DIM, hidden=8, layers=1)
    torch.save(dynamics_checkpoint(other, ["proprio"]), parts["dynamics"])
    with pytest.raises(ConfigError, match=r"models \['proprio'\], the world model filters"):
        _build(parts)
    _build(parts, dynamics="rssm", success_frames=2)  # the prior has no such limit


def test_a_success_claimed_outside_the_support_ends_the_episode_unpaid(parts: dict) -> None:
    """The decoded oracle says success on every env (its scene jumps); support admits only the env whose end
    effector sits where a demo succeeded: it is paid, the other halts as a failure (terminated, reward 0)."""
    with pytest.raises(ConfigError, match="no real success positions"):
        build_imagination(ImaginationConfig(support_radius=0.02), parts["model"], success=_success,
                          classifier_path=parts["classifier"], dynamics_path=parts["dynamics"], execute=CHUNK,
                          obs_horizon=1, device="cpu")
    imagination = build_imagination(ImaginationConfig(reward="decoded_oracle", support_radius=0.02), parts["model"],
                                    success=_success, classifier_path=parts["classifier"],
                                    dynamics_path=parts["dynamics"], execute=CHUNK, obs_horizon=1, device="cpu",
                                    success_positions=[[0.0, 0.0, 0.0]])
    states = torch.zeros(2, 5)
    states[1, :3] = 0.1  # the second env's end effector: 17 cm from the only demo success
    env = imagination.env(parts["feats"][:2], states, num_envs=2, max_episode_steps=6)
    env.reset(torch.arange(2))
    env.dynamics = _Jump()
    out = env.step(torch.zeros(2, CHUNK, ACTION_DIM))
    assert out.terminated.tolist() == [True, True] and out.reward.tolist() == [1.0, 0.0]


class _Jump(torch.nn.Module):
    """Dynamics whose scene dim 0 rises by 1 in every chunk, the end effector held where it is."""

    def predict(self, state: torch.Tensor, actions: torch.Tensor, generator: object = None) -> torch.Tensor:
        frames = state[:, None].repeat(1, actions.shape[1], 1)
        frames[..., 3] += 1.0
        return frames


def test_state_imagination_conditions_on_the_last_obs_horizon_filtered_frames(parts: dict) -> None:
    """policy.obs_horizon 2 with the default imagination: the condition is (B, 2, D), the start padded at reset,
    then the chunk's last two filtered frames; its last frame is what obs_horizon 1 sees, bit for bit."""
    one = _build(parts).env(parts["feats"], parts["states"], num_envs=3, max_episode_steps=6)
    two = _build(parts, obs_horizon=2).env(parts["feats"], parts["states"], num_envs=3, max_episode_steps=6,
                                           obs_horizon=2)
    starts = torch.arange(3)
    cond1, cond2 = one.reset(starts), two.reset(starts)
    assert cond1.shape == (3, 1, parts["feats"].shape[1]) and cond2.shape == (3, 2, parts["feats"].shape[1])
    assert torch.equal(cond2[:, 0], cond2[:, 1]) and torch.equal(cond2[:, 1], cond1[:, 0])
    step1, step2 = one.step(_push(cond1)), two.step(_push(cond2))
    assert torch.equal(step2.obs[:, -1], step1.obs[:, 0])
    assert not torch.equal(step2.obs[:, 0], step2.obs[:, 1])  # two different filtered frames of the chunk
    torch.testing.assert_close(step2.success_prob, step1.success_prob, atol=0, rtol=0)
    outcomes = _build(parts, obs_horizon=2).successes(lambda c: _push(c), parts["feats"], parts["states"],
                                                      repeats=2, max_episode_steps=4, execute=CHUNK, obs_horizon=2)
    assert outcomes.shape == (2, 3)

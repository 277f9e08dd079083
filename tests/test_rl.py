"""Fine-tuning in imagination: GAE, reward scaling, DPPO log-probs and updates, the dream env, the loop."""
from __future__ import annotations

import math

import pytest
import torch

from diwa.config import FinetuneConfig, PolicyConfig, WorldModelConfig
from diwa.evaluation.sensitivity import perturb_chunk
from diwa.policy import build_policy
from diwa.rl.advantages import RunningRewardScaler, gae
from diwa.imagination import DreamEnv, filtered_successes, imagine_episodes, imagined_successes, replayed_successes
from diwa.rl.finetune import finetune
from diwa.rl.ppo import DiffusionPPO, clip_schedule
from diwa.imagination import StateDreamEnv, state_imagined_successes
from diwa.world_model.train import build_world_model

torch.set_num_threads(1)

COND_DIM, ACTION_DIM = 4, 2
TINY_WM = WorldModelConfig(deter=8, stoch=2, classes=2, hidden=16)  # features: 8 + 2 * 2 = 12


def _policy(cond_dim: int = COND_DIM, action_dim: int = ACTION_DIM, obs_horizon: int = 1, seed: int = 0,
            backbone: str = "mlp"):
    """A tiny DDPM policy (K = 6, chunk 2) with normalisers fitted on data covering [-1, 1]."""
    cfg = PolicyConfig(backbone=backbone, hidden=[32, 32], time_dim=16, denoising_steps=6, chunk=2, execute=2,
                       obs_horizon=obs_horizon, unet_dims=[16, 32], transformer_dim=16, transformer_heads=2,
                       transformer_layers=1)
    policy = build_policy(cfg, cond_dim, action_dim, seed=seed)
    gen = torch.Generator().manual_seed(seed + 100)
    policy.fit_normalizers(torch.randn(256, obs_horizon, cond_dim, generator=gen),
                           torch.rand(256, cfg.chunk, action_dim, generator=gen) * 2 - 1)
    return policy


def _ft(**over: object) -> FinetuneConfig:
    base = {"ft_denoising_steps": 3, "critic_hidden": [16], "minibatch": 64, "update_epochs": 2}
    return FinetuneConfig(**{**base, **over})


# ---------------------------------------------------------------- advantages


def test_gae_hand_computed_with_truncation_and_termination() -> None:
    gamma, lam = 0.9, 0.5
    # env 0 is truncated after step 1 (bootstraps from next_values[1] = 3.0); env 1 terminates after step 1.
    rewards = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])  # (S=3, B=2)
    values = torch.tensor([[0.5, 1.0], [1.0, 2.0], [2.0, 0.5]])
    next_values = torch.tensor([[1.0, 2.0], [3.0, 5.0], [4.0, 1.0]])
    terminated = torch.tensor([[False, False], [False, True], [False, False]])
    ends = torch.tensor([[False, False], [True, True], [False, False]])
    adv, ret = gae(rewards, values, next_values, terminated, ends, gamma, lam)
    # env 0: s2: d = 2 + .9*4 - 2 = 3.6, A = 3.6 (rollout end)
    #        s1: d = 0 + .9*3 - 1 = 1.7, A = 1.7 (episode end: nothing flows back from s2)
    #        s0: d = 1 + .9*1 - .5 = 1.4, A = 1.4 + .9*.5*1.7 = 2.165
    # env 1: s2: d = 0 + .9*1 - .5 = 0.4, A = 0.4
    #        s1: d = 1 + 0 (terminated: no bootstrap from 5.0) - 2 = -1.0, A = -1.0
    #        s0: d = 0 + .9*2 - 1 = 0.8, A = 0.8 + .45*(-1.0) = 0.35
    expected_adv = torch.tensor([[2.165, 0.35], [1.7, -1.0], [3.6, 0.4]])
    torch.testing.assert_close(adv, expected_adv, atol=1e-6, rtol=0)
    # returns = advantages + values: env 0 [2.665, 2.7, 5.6], env 1 [1.35, 1.0, 0.9]
    torch.testing.assert_close(ret, torch.tensor([[2.665, 1.35], [2.7, 1.0], [5.6, 0.9]]), atol=1e-6, rtol=0)


def test_gae_with_lambda_one_and_no_ends_is_the_bootstrapped_discounted_return() -> None:
    gamma = 0.5
    rewards = torch.tensor([[1.0], [2.0], [4.0]])
    values = torch.tensor([[10.0], [-3.0], [7.0]])  # with lambda = 1 the intermediate values cancel
    next_values = torch.tensor([[-3.0], [7.0], [8.0]])
    none = torch.zeros(3, 1, dtype=torch.bool)
    _, ret = gae(rewards, values, next_values, none, none, gamma, 1.0)
    # G0 = 1 + .5*2 + .25*4 + .125*8 = 4, G1 = 2 + .5*4 + .25*8 = 6, G2 = 4 + .5*8 = 8
    torch.testing.assert_close(ret, torch.tensor([[4.0], [6.0], [8.0]]))


def test_running_reward_scaler_gives_unit_scale_returns_and_resets_on_ends() -> None:
    gamma, num_envs, steps = 0.99, 16, 3000
    gen = torch.Generator().manual_seed(0)
    scaler = RunningRewardScaler(num_envs, gamma)
    scaled_return = torch.zeros(num_envs, dtype=torch.float64)
    late = []
    for t in range(steps):
        rewards = 5.0 * torch.randn(num_envs, generator=gen)
        ends = torch.rand(num_envs, generator=gen) < 0.01
        scaled = scaler(rewards, ends)
        ratio = scaled / rewards
        assert torch.allclose(ratio, ratio[0].expand_as(ratio))  # one positive factor for the whole step
        assert ratio[0] > 0
        scaled_return = gamma * scaled_return + scaled.double()
        if t >= steps // 2:
            late.append(scaled_return.clone())
        scaled_return[ends] = 0.0
        # the scaler's own running return restarts where an episode ended
        assert (scaler.returns[ends] == 0).all()
        if ends.any() and (~ends).any():
            assert (scaler.returns[~ends] != 0).all()
    std = torch.stack(late).std().item()
    assert 0.7 < std < 1.3, std
    state = scaler.state_dict()
    assert state["count"] == steps * num_envs and state["var"] > 0


# ---------------------------------------------------------------- DPPO


def test_action_noise_is_off_at_zero_and_stays_inside_the_action_bounds() -> None:
    chunk = torch.zeros(4000, 4, 2)  # (B, Te, A)
    low, high = torch.tensor([-1.0, -0.1]), torch.tensor([1.0, 0.1])
    assert perturb_chunk(chunk, 0.0, low, high) is chunk
    noisy = perturb_chunk(chunk, 0.3, low, high, torch.Generator().manual_seed(0))
    assert noisy.shape == chunk.shape
    assert abs(float(noisy[..., 0].std()) - 0.3) < 0.01  # the wide dim is barely clipped
    assert float(noisy[..., 1].abs().max()) == pytest.approx(0.1)  # the narrow one is clipped to its bounds
    assert float((noisy[..., 1].abs() == 0.1).float().mean()) > 0.6  # P(|N(0, .3²)| > .1) = .74


def test_clip_schedule_grows_from_base_to_clip() -> None:
    clips = clip_schedule(6, 0.001, 0.01, 3.0)
    assert clips.shape == (6,)
    assert clips[0].item() == pytest.approx(0.001) and clips[-1].item() == pytest.approx(0.01)
    steps = clips.diff()
    assert (steps > 0).all() and (steps.diff() > 0).all()  # monotone and exponential (accelerating)
    linear = clip_schedule(5, 0.1, 0.5, 0.0)
    torch.testing.assert_close(linear, torch.linspace(0.1, 0.5, 5))
    assert clip_schedule(1, 0.001, 0.01, 3.0).tolist() == [pytest.approx(0.01)]
    ppo = DiffusionPPO(_policy(), _ft(clip_base=0.002, clip=0.02))
    torch.testing.assert_close(ppo.clips, clip_schedule(3, 0.002, 0.02, 3.0))
    assert ppo.denoise_discount[-1].item() == 1.0 and ppo.denoise_discount[0].item() == pytest.approx(0.99 ** 2)


def test_ppo_rejects_bad_setups() -> None:
    with pytest.raises(ValueError, match="ft_denoising_steps"):
        DiffusionPPO(_policy(), _ft(ft_denoising_steps=7))
    gaussian = build_policy(PolicyConfig(backbone="gaussian", hidden=[8], chunk=2, execute=2), COND_DIM, ACTION_DIM)
    with pytest.raises(TypeError, match="diffusion"):
        DiffusionPPO(gaussian, _ft())


def test_ratio_is_exactly_one_for_the_unchanged_policy() -> None:
    ppo = DiffusionPPO(_policy(), _ft())
    cond = torch.randn(12, 1, COND_DIM, generator=torch.Generator().manual_seed(0))
    sample = ppo.sample(cond, torch.Generator().manual_seed(1))
    assert sample.actions.shape == (12, 2, ACTION_DIM)
    assert sample.chain.shape == (12, 4, 2, ACTION_DIM) and sample.log_probs.shape == (12, 3)
    # the chain ends in x_0, whose clipped un-normalised value is the executed chunk
    torch.testing.assert_close(ppo.policy.to_actions(sample.chain[:, -1]), sample.actions)
    cond_n = ppo.base.encode_cond(cond)
    logp, std = ppo.chain_log_probs(cond_n, sample.chain)
    assert logp.shape == std.shape == (12, 3) and (std >= ppo.cfg.min_std - 1e-7).all()
    assert torch.equal(logp, sample.log_probs)
    steps = torch.arange(12) % 3
    logp_one, std_one = ppo.chain_log_probs(cond_n, sample.chain, steps=steps)
    assert logp_one.shape == std_one.shape == (12,)
    ratio = (logp_one - sample.log_probs[torch.arange(12), steps]).exp()
    torch.testing.assert_close(ratio, torch.ones(12), atol=1e-6, rtol=0)
    torch.testing.assert_close(std_one, std[torch.arange(12), steps], atol=1e-7, rtol=0)
    # the base's log-probs of its own chains are just as consistent
    base_sample = ppo.sample(cond, torch.Generator().manual_seed(2), use_base=True)
    torch.testing.assert_close(ppo.chain_log_probs(cond_n, base_sample.chain, policy=ppo.base)[0],
                               base_sample.log_probs, atol=1e-6, rtol=0)


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer"])  # every diffusion backbone fine-tunes
def test_one_update_moves_actions_toward_the_rewarded_side(backbone: str) -> None:
    ppo = DiffusionPPO(_policy(backbone=backbone), _ft(actor_lr=1e-3, bc_alpha=0.0, target_kl=None, update_epochs=5,
                                      minibatch=512, clip=0.2, clip_base=0.1))
    base_params = [p.detach().clone() for p in ppo.policy.net.parameters()]
    cond = torch.randn(256, 1, COND_DIM, generator=torch.Generator().manual_seed(0))

    def mean_first_action() -> float:  # common random numbers: the same noise before and after
        return ppo.sample(cond, torch.Generator().manual_seed(5)).actions[:, 0, 0].mean().item()

    before = mean_first_action()
    sample = ppo.sample(cond, torch.Generator().manual_seed(1))
    first = sample.actions[:, 0, 0]
    reward = (first > first.median()).float()  # the larger half is rewarded: both outcomes occur
    assert 0.4 < reward.mean().item() < 0.6
    stats = ppo.update(cond, sample.chain, sample.log_probs, reward - reward.mean(), reward,
                       generator=torch.Generator().manual_seed(2))
    after = mean_first_action()
    assert after > before + 0.02, (before, after)  # common random numbers: a move, not noise
    assert stats["epochs"] == 5.0 and math.isnan(stats["bc_loss"])
    assert all(math.isfinite(stats[k]) for k in ("policy_loss", "value_loss", "approx_kl", "ratio", "std"))
    # the frozen base did not move: its samples are those of the original weights
    for p, q in zip(ppo.base.net.parameters(), base_params):
        assert torch.equal(p, q)
    assert any(not torch.equal(p, q) for p, q in zip(ppo.policy.net.parameters(), base_params))


def test_normalised_advantages_ignore_their_scale() -> None:
    """Advantages are normalised per minibatch: a and 1000 a give the same update."""
    cond = torch.randn(256, 1, COND_DIM, generator=torch.Generator().manual_seed(0))
    adv = torch.randn(256, generator=torch.Generator().manual_seed(3))

    def drift(scale: float) -> float:  # mean |tuned - base| action after one update
        ppo = DiffusionPPO(_policy(), _ft(actor_lr=1e-3, bc_alpha=0.05, target_kl=None, minibatch=512,
                                          clip=0.2, clip_base=0.1))
        sample = ppo.sample(cond, torch.Generator().manual_seed(1))
        ppo.update(cond, sample.chain, sample.log_probs, scale * adv, torch.ones(256),
                   generator=torch.Generator().manual_seed(2))
        tuned = ppo.sample(cond, torch.Generator().manual_seed(5)).actions  # common random numbers
        base = ppo.sample(cond, torch.Generator().manual_seed(5), use_base=True).actions
        return (tuned - base).abs().mean().item()

    moved = drift(1.0)
    assert moved > 0  # the update moved the policy at all
    assert drift(1e-3) == pytest.approx(moved, rel=1e-3)


def test_critic_only_update_leaves_the_actor_alone() -> None:
    ppo = DiffusionPPO(_policy(), _ft(bc_alpha=0.05, critic_lr=1e-2))
    cond = torch.randn(16, 1, COND_DIM, generator=torch.Generator().manual_seed(0))
    sample = ppo.sample(cond, torch.Generator().manual_seed(1))
    returns = torch.full((16,), 3.0)
    before = [p.detach().clone() for p in ppo.policy.net.parameters()]
    first = ppo.update(cond, sample.chain, sample.log_probs, torch.zeros(16), returns, actor=False)
    for _ in range(40):
        last = ppo.update(cond, sample.chain, sample.log_probs, torch.zeros(16), returns, actor=False)
    assert all(torch.equal(p, q) for p, q in zip(ppo.policy.net.parameters(), before))
    assert math.isnan(first["policy_loss"]) and last["value_loss"] < 0.1 * first["value_loss"]
    assert ppo.value(cond).sub(3.0).abs().mean().item() < 0.4  # the critic learned the returns


# ---------------------------------------------------------------- the dream env


def _world_model(seed: int = 0):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_world_model({"proprio": (3,)}, ACTION_DIM, TINY_WM)


def test_dream_env_terminates_truncates_and_resets() -> None:
    model = _world_model()
    dim = model.rssm.feat_dim
    starts = 10.0 + torch.arange(5.0)[:, None].repeat(1, dim)  # recognisable start features, row i all 10 + i
    probs = torch.tensor([0.9, 0.1, 0.6])  # envs 0 and 2 succeed whenever they step, env 1 never
    env = DreamEnv(model, lambda feats, starts: probs.clone(), starts, num_envs=3, max_episode_steps=4, obs_horizon=2,
                   generator=torch.Generator().manual_seed(0))

    def is_start(obs: torch.Tensor) -> bool:  # (To, D): one start row, repeated over the horizon
        return bool((obs == obs[0]).all()) and bool((starts == obs[0]).all(1).any())

    obs = env.reset()
    assert obs.shape == (3, 2, dim) and all(is_start(o) for o in obs)
    chunk = torch.rand(3, 2, ACTION_DIM, generator=torch.Generator().manual_seed(1)) * 2 - 1
    # what the prior predicts from these starts (modes of the latents)
    expected = model.rssm.imagine(model.rssm.split_features(obs[:, -1]), chunk, sample=False).features()
    out = env.step(chunk)
    assert out.obs.shape == out.final_obs.shape == (3, 2, dim)
    torch.testing.assert_close(out.final_obs, expected)  # the last To imagined frames, before any reset
    assert out.terminated.tolist() == [True, False, True] and out.truncated.tolist() == [False, False, False]
    assert out.reward.tolist() == [1.0, 0.0, 1.0] and torch.equal(out.success_prob, probs)
    assert is_start(out.obs[0]) and is_start(out.obs[2])  # auto-reset where the episode ended
    assert not is_start(out.final_obs[0])
    torch.testing.assert_close(out.obs[1], out.final_obs[1])  # env 1 goes on
    assert env.elapsed.tolist() == [0, 2, 0]

    out = env.step(chunk)  # env 1 reaches 4 env steps (2 chunks of 2): truncated, not terminated
    assert out.terminated.tolist() == [True, False, True] and out.truncated.tolist() == [False, True, False]
    assert out.reward[1].item() == 0.0
    assert all(is_start(o) for o in out.obs) and not is_start(out.final_obs[1])
    assert env.elapsed.tolist() == [0, 0, 0]

    # one action per step: the horizon slides by one imagined frame
    prev = out.obs.clone()
    env.success_threshold = 0.95  # nobody succeeds now
    out = env.step(chunk[:, :1])
    assert not out.terminated.any() and not out.truncated.any()
    torch.testing.assert_close(out.obs[:, 0], prev[:, 1])
    torch.testing.assert_close(out.obs[:, 1], model.rssm.img_step(model.rssm.split_features(prev[:, 1]),
                                                                   chunk[:, 0], False).features())
    with pytest.raises(ValueError, match="start_feats"):
        DreamEnv(model, lambda f, s: probs, torch.zeros(0, dim), num_envs=3, max_episode_steps=4)


def test_success_must_hold_on_the_last_success_frames_of_a_chunk() -> None:
    model = _world_model()
    starts = torch.zeros(2, model.rssm.feat_dim)
    shown = []

    def reward_fn(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        # (B*k, D), env-major: env 0's frames, then env 1's
        shown.append(len(feats))
        return torch.tensor([0.9, 0.9, 0.2, 0.9])  # env 0 succeeds on both frames, env 1 only on the last

    env = DreamEnv(model, reward_fn, starts, num_envs=2, max_episode_steps=8, success_frames=2)
    env.reset()
    out = env.step(torch.zeros(2, 4, ACTION_DIM))
    assert shown == [4] and out.terminated.tolist() == [True, False]
    torch.testing.assert_close(out.success_prob, torch.tensor([0.9, 0.2]))
    with pytest.raises(ValueError, match="success_frames"):
        DreamEnv(model, reward_fn, starts, num_envs=2, max_episode_steps=8, success_frames=0)


def test_reward_sees_each_envs_own_episode_start_and_a_reset_env_its_new_one() -> None:
    model = _world_model()
    dim = model.rssm.feat_dim
    pool = torch.randn(4, dim, generator=torch.Generator().manual_seed(3))
    seen: list[torch.Tensor] = []

    def reward_fn(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        seen.append(starts.clone())
        return torch.tensor([0.9, 0.1])  # env 0 succeeds (and restarts) every chunk, env 1 never

    env = DreamEnv(model, reward_fn, pool, num_envs=2, max_episode_steps=40, generator=torch.Generator().manual_seed(0))
    env.reset(pool[:2])
    first = env.step(torch.zeros(2, 4, ACTION_DIM))
    env.step(torch.zeros(2, 4, ACTION_DIM))
    torch.testing.assert_close(seen[0], pool[:2])  # the starts it was reset to
    torch.testing.assert_close(seen[1][0], first.obs[0, -1])  # env 0 restarted: its new start is its new condition
    torch.testing.assert_close(seen[1][1], pool[1])  # env 1 still in its first episode


def test_imagined_episodes_start_where_told_and_end_at_first_success_or_the_limit() -> None:
    model = _world_model()
    dim = model.rssm.feat_dim
    starts = torch.randn(3, dim, generator=torch.Generator().manual_seed(2))
    seen = []

    def act(obs: torch.Tensor) -> torch.Tensor:  # (B, To, D) -> (B, 2, A), records what it was shown
        seen.append(obs.clone())
        return torch.zeros(len(obs), 2, ACTION_DIM)

    calls = iter([torch.tensor([0.0, 0.9, 0.0]), torch.tensor([0.0, 0.0, 0.7]), torch.tensor([0.9, 0.9, 0.9])])
    env = DreamEnv(model, lambda f, s: next(calls), starts[:1], num_envs=3, max_episode_steps=4)
    success, length = imagine_episodes(env, act, starts, execute=2)
    torch.testing.assert_close(seen[0][:, 0], starts)  # each env starts from its own given start, not a random one
    # env 1 succeeds after 2 steps, env 2 after 4; env 0 hits the 4-step limit (its later success is a new episode)
    assert success.tolist() == [False, True, True] and length.tolist() == [4, 2, 4] and len(seen) == 2
    with pytest.raises(ValueError, match="starts must be"):
        env.reset(starts[:2])


def test_imagined_successes_tile_every_start_repeats_times() -> None:
    model = _world_model()
    dim = model.rssm.feat_dim
    starts = torch.stack([torch.full((dim,), -5.0), torch.full((dim,), 5.0)])  # (2, D)
    first = []

    def act(obs: torch.Tensor) -> torch.Tensor:
        if not first:
            first.append(obs[:, 0, 0].clone())
        return torch.zeros(len(obs), 1, ACTION_DIM)

    # success exactly for the envs that started from the second start (the reward reads the sign of the start)
    out = imagined_successes(model, lambda f, s: (first[0] > 0).float(), act, starts, repeats=3, max_episode_steps=2,
                             execute=1)
    assert out.shape == (3, 2) and out.tolist() == [[False, True]] * 3


def test_replay_rolls_the_prior_with_each_episodes_own_actions_then_holds_still() -> None:
    model = _world_model()
    dim = model.rssm.feat_dim
    gen = torch.Generator().manual_seed(3)
    starts = torch.randn(2, dim, generator=gen)
    actions = [torch.rand(3, ACTION_DIM, generator=gen) * 2 - 1, torch.rand(1, ACTION_DIM, generator=gen) * 2 - 1]
    padded = torch.zeros(2, 4, ACTION_DIM)
    padded[0, :3], padded[1, :1] = actions[0], actions[1]
    expected = model.rssm.imagine(model.rssm.split_features(starts), padded, sample=False).features()  # (2, 4, D)
    shown = []

    def never(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        shown.append(feats.clone())
        return torch.zeros(len(feats))

    out = replayed_successes(model, never, starts, actions, repeats=2, max_episode_steps=4, execute=2)
    assert out.shape == (2, 2) and not out.any()
    torch.testing.assert_close(shown[0], expected[:, 1].repeat(2, 1))  # the chunk ends, at steps 2 and 4
    torch.testing.assert_close(shown[1], expected[:, 3].repeat(2, 1))
    second_succeeds = replayed_successes(model, lambda f, s: torch.tensor([0.0, 0.9, 0.0, 0.9]), starts, actions,
                                         repeats=2, max_episode_steps=4, execute=2)
    assert second_succeeds.tolist() == [[False, True]] * 2
    with pytest.raises(ValueError, match="action sequences"):
        replayed_successes(model, never, starts, actions[:1], repeats=1, max_episode_steps=4, execute=2)


def test_finetune_runs_in_imagination_only(monkeypatch: pytest.MonkeyPatch) -> None:
    import mujoco

    from diwa.envs.playtable import PlayTableEnv

    def no_simulator(*args, **kwargs):
        raise AssertionError("fine-tuning touched the simulator")

    monkeypatch.setattr(PlayTableEnv, "__init__", no_simulator)
    monkeypatch.setattr(PlayTableEnv, "step", no_simulator)
    monkeypatch.setattr(mujoco, "mj_step", no_simulator)

    model = _world_model()
    dim = model.rssm.feat_dim
    gen = torch.Generator().manual_seed(0)
    starts = torch.randn(20, dim, generator=gen)

    def reward_fn(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:  # success for about half of the imagined states
        return torch.sigmoid(20 * feats[:, 0])

    cfg = _ft(envs=4, steps_per_iter=3, max_episode_steps=4, iterations=2, critic_warmup_iters=1, minibatch=16)
    policy = _policy(cond_dim=dim, obs_horizon=2)
    ppo = DiffusionPPO(policy, cfg)
    env = DreamEnv(model, reward_fn, starts, num_envs=cfg.envs, max_episode_steps=cfg.max_episode_steps,
                   obs_horizon=2, generator=torch.Generator().manual_seed(1))
    initial = [p.detach().clone() for p in ppo.policy.net.parameters()]
    actor_moved = []
    steps = []  # every DreamStep the loop got, to recount its statistics from
    env_step = env.step

    def recorded_step(chunk: torch.Tensor):
        steps.append(env_step(chunk))
        return steps[-1]

    env.step = recorded_step

    def on_iteration(iteration: int, row: dict[str, float]) -> None:
        actor_moved.append(any(not torch.equal(p, q) for p, q in zip(ppo.policy.net.parameters(), initial)))

    history = finetune(ppo, env, cfg, execute=2, seed=0, on_iteration=on_iteration)
    assert [row["iteration"] for row in history] == [1, 2]
    assert [row["actor_updated"] for row in history] == [0.0, 1.0]
    assert actor_moved == [False, True]  # the first iteration warms up the critic only
    assert len(steps) == cfg.iterations * cfg.steps_per_iter
    for i, row in enumerate(history):
        assert math.isfinite(row["value_loss"])
        mine = steps[i * cfg.steps_per_iter:(i + 1) * cfg.steps_per_iter]
        successes = int(sum(s.terminated.sum() for s in mine))
        episodes = int(sum((s.terminated | s.truncated).sum() for s in mine))
        # 3 chunks of 2 env steps against a limit of 4: every env ends at least one episode per iteration
        assert row["episodes"] == episodes >= cfg.envs
        assert 0 < successes < episodes  # the reward succeeds for some imagined states and not others
        assert row["imagined_success_rate"] == successes / episodes  # a real number from the counts, never NaN
        assert row["imagined_return"] == pytest.approx(float(sum(s.reward.sum() for s in mine)) / episodes)
        assert row["success_prob_mean"] == pytest.approx(float(torch.cat([s.success_prob for s in mine]).mean()))
    assert math.isnan(history[0]["policy_loss"]) and math.isfinite(history[1]["policy_loss"])


def test_online_env_batch_counts_real_steps_and_resets_without_touching_other_envs() -> None:
    from diwa.envs.playtable import PlayTableEnv
    from diwa.rl.online import RealEnvBatch
    from diwa.world_model.featurizer import Featurizer

    torch.manual_seed(0)
    model = build_world_model({"proprio": (8,), "scene": (6,)}, 7, TINY_WM)
    featurizer = Featurizer(model)
    envs = [PlayTableEnv(obs_keys=("proprio", "scene")) for _ in range(2)]
    batch = RealEnvBatch(envs, featurizer, skill="turn_on_led", max_episode_steps=6, obs_horizon=2, seed=3)
    obs = batch.reset()
    assert obs.shape == (2, 2, featurizer.feat_dim) and torch.equal(obs[:, 0], obs[:, 1])
    out = batch.step(torch.zeros(2, 4, 7))  # no-op actions never press the button
    assert batch.env_steps == 8 and not out.terminated.any() and not out.truncated.any()
    h_before = batch.state.h.clone()
    out = batch.step(torch.zeros(2, 4, 7))  # 4 more steps would pass the limit: both stop at 6 and reset
    assert batch.env_steps == 12 and out.truncated.all() and (batch.elapsed == 0).all()
    assert not torch.equal(batch.state.h, h_before)  # new episodes were filtered from their first frame
    assert not torch.equal(out.obs, out.final_obs)


def test_filtered_successes_apply_the_success_rule_at_chunk_ends_and_the_last_frame() -> None:
    # feature 0 of a frame is its P(success); feature 1 records the start the reward was handed
    def reward_fn(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        assert torch.equal(starts, feats[:1].expand_as(feats))
        return feats[:, 0]

    def episode(*probs: float) -> torch.Tensor:
        return torch.tensor([[p, 7.0] for p in probs])

    episodes = [episode(0.0, 0.9, 0.1, 0.1, 0.1),  # fires only off a chunk end (frame 1): not a success
                episode(0.0, 0.1, 0.1, 0.1, 0.9),  # fires at the chunk end, frame 4
                episode(0.0, 0.1, 0.1, 0.1, 0.1, 0.8),  # fires on the last frame (a real success ends there)
                episode(0.9)]  # a start only: no chunk end
    fired = filtered_successes(reward_fn, episodes, execute=4)
    assert fired.tolist() == [False, True, True, False]
    # two frames must agree: frame 4 alone no longer counts, frames 3 and 4 do
    assert filtered_successes(reward_fn, [episode(0, 0, 0, 0.1, 0.9), episode(0, 0, 0, 0.8, 0.9)], execute=4,
                              success_frames=2).tolist() == [False, True]



# ---------------------------------------------------------------- imagination with state dynamics


def _state_world_model(seed: int = 0):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_world_model({"proprio": (3,), "scene": (2,)}, ACTION_DIM, TINY_WM)


class _Drift(torch.nn.Module):
    """A stand-in ChunkDynamics: every action adds its sum to every state dim (frames (B, Ta, S))."""

    chunk = 2

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return state[:, None] + actions.sum(-1, keepdim=True).cumsum(1)

    def predict(self, state: torch.Tensor, actions: torch.Tensor, generator=None) -> torch.Tensor:
        return self(state, actions)


def test_state_dream_env_filters_the_dynamics_frames_and_rewards_the_imagined_state() -> None:
    model = _state_world_model()
    gen = torch.Generator().manual_seed(0)
    states = torch.randn(6, 5, generator=gen)  # proprio (3) + scene (2)
    filt = model.rssm.initial(6, torch.device("cpu"))
    filt.h = torch.randn(6, TINY_WM.deter, generator=gen)
    feats = filt.features()
    seen = {}

    def reached(now: torch.Tensor, start: torch.Tensor) -> torch.Tensor:  # success: scene dim 0 rose by 1
        seen["start"] = start.clone()
        return (now[:, 3] - start[:, 3] > 1.0).float()

    env = StateDreamEnv(model, _Drift(), feats, states, num_envs=2, max_episode_steps=4, state_reward=reached,
                        generator=torch.Generator().manual_seed(1))
    obs = env.reset(torch.tensor([0, 1]))
    torch.testing.assert_close(obs[:, 0], feats[:2])
    chunk = torch.tensor([[[0.5, 0.5], [0.5, 0.5]], [[0.0, 0.0], [0.1, 0.0]]])  # env 0 drifts +2, env 1 +0.1
    expected = type(filt)(filt.h[:2].clone(), filt.z[:2].clone())
    frames = _Drift()(states[:2], chunk)
    embeds = model.embed({"proprio": frames[..., :3], "scene": frames[..., 3:]})
    for j in range(2):  # what the RSSM's posterior makes of the predicted frames
        expected, _ = model.rssm.obs_step(expected, chunk[:, j], embeds[:, j], torch.zeros(2, dtype=torch.bool),
                                          sample=False)
    out = env.step(chunk)
    torch.testing.assert_close(out.final_obs[:, 0], expected.features())
    torch.testing.assert_close(seen["start"], states[:2])  # the reward reads each env's own start state
    assert out.terminated.tolist() == [True, False] and out.reward.tolist() == [1.0, 0.0]
    assert out.truncated.tolist() == [False, False]
    assert bool((feats == out.obs[0, 0]).all(1).any())  # env 0 auto-reset to a start
    torch.testing.assert_close(out.obs[1], out.final_obs[1])
    torch.testing.assert_close(env.states[1], frames[1, -1])  # env 1 goes on from its predicted state
    out = env.step(torch.zeros(2, 2, ACTION_DIM))
    assert out.truncated.tolist() == [False, True]  # env 1: 4 env steps without success
    with pytest.raises(ValueError, match="exactly one"):
        StateDreamEnv(model, _Drift(), feats, states, num_envs=2, max_episode_steps=4)
    with pytest.raises(ValueError, match="pair up"):
        StateDreamEnv(model, _Drift(), feats, states[:3], num_envs=2, max_episode_steps=4,
                      state_reward=reached)


def test_state_imagined_successes_replays_each_real_episode_and_runs_the_policy() -> None:
    model = _state_world_model()
    feats = model.rssm.initial(3, torch.device("cpu")).features()  # (3, D)
    states = torch.zeros(3, 5)

    def reached(now: torch.Tensor, start: torch.Tensor) -> torch.Tensor:  # success: scene dim 0 rose by 1
        return (now[:, 3] - start[:, 3] > 1.0).float()

    kwargs = dict(model=model, dynamics=_Drift(), state_reward=reached, obs_keys=("proprio", "scene"))
    # each action adds its sum to the state: episode 0 rises 4 x 1.0, episode 1 stays, episode 2 rises 2 x 0.02
    replay = [torch.full((4, ACTION_DIM), 0.5), torch.zeros(3, ACTION_DIM), torch.full((2, ACTION_DIM), 0.01)]
    replayed = state_imagined_successes(kwargs, None, feats, states, repeats=2, max_episode_steps=8, execute=2,
                                        replay=replay)
    assert replayed.tolist() == [[True, False, False]] * 2
    pushing = state_imagined_successes(kwargs, lambda obs: torch.full((len(obs), 2, ACTION_DIM), 0.5), feats,
                                       states, repeats=1, max_episode_steps=8, execute=2)
    assert pushing.tolist() == [[True, True, True]]
    with pytest.raises(ValueError, match="action sequences"):
        state_imagined_successes(kwargs, None, feats, states, repeats=1, max_episode_steps=8, execute=2,
                                 replay=replay[:2])


def test_state_dream_env_with_an_ensemble_steps_each_env_with_a_member_drawn_per_chunk() -> None:
    from diwa.world_model.dynamics import ChunkDynamics, DynamicsEnsemble

    def constant_step(step: float) -> ChunkDynamics:  # every action moves every state dim by `step`
        member = ChunkDynamics(5, 2, ACTION_DIM, hidden=8, layers=1)
        with torch.no_grad():
            member.net[-1].weight.zero_()
            member.net[-1].bias.zero_()
            member.d_mean.copy_(torch.tensor([step] * 5 + [2 * step] * 5))
        return member.eval()

    model = _state_world_model()
    states = torch.zeros(1, 5)
    feats = model.rssm.initial(1, torch.device("cpu")).features()
    env = StateDreamEnv(model, DynamicsEnsemble([constant_step(1.0), constant_step(-1.0)]), feats, states,
                        num_envs=64, max_episode_steps=100, state_reward=lambda now, start: torch.zeros(len(now)),
                        generator=torch.Generator().manual_seed(0))
    env.reset()
    env.step(torch.zeros(64, 2, ACTION_DIM))
    first = env.states[:, 0].clone()
    assert set(first.tolist()) == {2.0, -2.0}  # every env moved by one member or the other, both drawn
    env.step(torch.zeros(64, 2, ACTION_DIM))
    assert set((env.states[:, 0] - first).tolist()) == {2.0, -2.0}
    assert 0 < int(((env.states[:, 0] - first) != first).sum()) < 64  # drawn again per chunk, not per episode

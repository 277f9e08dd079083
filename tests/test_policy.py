"""Diffusion policy: schedule against diffusers, backbones, PPO log-prob consistency, multimodality, checkpoints."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from diwa.config import PolicyConfig
from diwa.policy import (
    DiffusionPolicy,
    GaussianPolicy,
    NoiseSchedule,
    build_policy,
    ddim_timesteps,
    load_policy,
    make_chunks,
    policy_checkpoint,
    train_policy,
)
from diwa.policy.backbones import make_backbone
from diwa.policy.schedule import linear_betas

torch.set_num_threads(1)

K = 20
SMALL = {"hidden": [32, 32], "unet_dims": [16, 32], "transformer_dim": 32, "transformer_heads": 2,
         "transformer_layers": 1, "time_dim": 16}


def _ddpm_ref(steps: int = K) -> DDPMScheduler:
    return DDPMScheduler(num_train_timesteps=steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         clip_sample_range=1.0, prediction_type="epsilon", variance_type="fixed_small")


def _fitted(backbone: str = "mlp", obs_horizon: int = 1, chunk: int = 4, cond_dim: int = 6, action_dim: int = 3,
            **over: object) -> DiffusionPolicy | GaussianPolicy:
    cfg = PolicyConfig(backbone=backbone, obs_horizon=obs_horizon, chunk=chunk, execute=1, **{**SMALL, **over})
    policy = build_policy(cfg, cond_dim, action_dim, seed=0)
    gen = torch.Generator().manual_seed(1)
    policy.fit_normalizers(3 * torch.randn(64, obs_horizon, cond_dim, generator=gen) + 1,
                           torch.rand(64, chunk, action_dim, generator=gen) * 4 - 2)
    return policy.eval()


# ---------------------------------------------------------------- schedule vs diffusers


@pytest.mark.parametrize("steps", [K, 100])
def test_cosine_betas_and_alphas_cumprod_match_diffusers(steps: int) -> None:
    ref, ours = _ddpm_ref(steps), NoiseSchedule(steps, "cosine")
    torch.testing.assert_close(ours.betas, ref.betas, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(ours.alphas_cumprod, ref.alphas_cumprod, atol=1e-6, rtol=1e-5)


def test_linear_betas_match_diffusers() -> None:
    steps, scale = 50, 1000 / 50
    ref = DDPMScheduler(num_train_timesteps=steps, beta_schedule="linear", beta_start=1e-4 * scale,
                        beta_end=0.02 * scale)
    ours = NoiseSchedule(steps, "linear")
    torch.testing.assert_close(ours.betas, ref.betas, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(ours.alphas_cumprod, ref.alphas_cumprod, atol=1e-6, rtol=1e-5)
    assert linear_betas(20).max().item() == pytest.approx(0.999)  # the rescaled range is capped


def test_q_sample_matches_diffusers_add_noise() -> None:
    ref, ours = _ddpm_ref(), NoiseSchedule(K)
    gen = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(6, 4, 3, generator=gen), torch.randn(6, 4, 3, generator=gen)
    t = torch.tensor([0, 3, 7, 11, 15, 19])
    torch.testing.assert_close(ours.q_sample(x0, t, noise), ref.add_noise(x0, noise, t), atol=1e-6, rtol=1e-5)


def test_ddpm_step_posterior_matches_diffusers() -> None:
    ref, ours = _ddpm_ref(), NoiseSchedule(K)
    ref.set_timesteps(K)
    assert ref.timesteps.tolist() == list(range(K - 1, -1, -1))
    gen = torch.Generator().manual_seed(0)
    for t in ref.timesteps.tolist():
        x, eps = 2 * torch.randn(5, 4, 3, generator=gen), torch.randn(5, 4, 3, generator=gen)  # x_0 gets clipped
        out = ref.step(eps, t, x, generator=torch.Generator().manual_seed(t))
        torch.testing.assert_close(ours.predict_x0(x, t, eps).clamp(-1, 1), out.pred_original_sample,
                                   atol=1e-5, rtol=1e-5)
        _, var, _ = ours.posterior(x, x, t)
        torch.testing.assert_close(var.flatten()[0], ref._get_variance(t), atol=1e-7, rtol=1e-5)
        mean, std = ours.ddpm_step(x, t, eps)
        if t > 0:
            torch.testing.assert_close(std.flatten()[0] ** 2, ref._get_variance(t), atol=1e-7, rtol=1e-4)
            noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(t))  # diffusers' draw
            torch.testing.assert_close(mean + std * noise, out.prev_sample, atol=1e-5, rtol=1e-5)
        else:  # diffusers adds no noise at t = 0; our std there is the clipped-log-variance floor
            assert std.max().item() == pytest.approx(1e-10)
            torch.testing.assert_close(mean, out.prev_sample, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("ddim_steps", [5, 4])
@pytest.mark.parametrize("clipped_eps", [True, False])
def test_ddim_step_matches_diffusers(ddim_steps: int, clipped_eps: bool) -> None:
    ref = DDIMScheduler(num_train_timesteps=K, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                        clip_sample_range=1.0, prediction_type="epsilon", timestep_spacing="trailing",
                        set_alpha_to_one=True)
    ref.set_timesteps(ddim_steps)
    ours = NoiseSchedule(K)
    ts = ddim_timesteps(K, ddim_steps)
    assert ref.timesteps.tolist() == ts and ts[0] == K - 1
    gen = torch.Generator().manual_seed(0)
    for t, t_prev in zip(ts, [*ts[1:], -1], strict=True):
        x, eps = 2 * torch.randn(5, 4, 3, generator=gen), torch.randn(5, 4, 3, generator=gen)
        out = ref.step(eps, t, x, eta=0.0, use_clipped_model_output=clipped_eps)
        mine = ours.ddim_step(x, t, t_prev, eps, clipped_eps=clipped_eps)
        torch.testing.assert_close(mine, out.prev_sample, atol=1e-5, rtol=1e-5)
        out = ref.step(eps, t, x, eta=0.5, use_clipped_model_output=clipped_eps,
                       generator=torch.Generator().manual_seed(t))
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(t))
        mine = ours.ddim_step(x, t, t_prev, eps, eta=0.5, noise=noise, clipped_eps=clipped_eps)
        torch.testing.assert_close(mine, out.prev_sample, atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- backbones


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer"])
@pytest.mark.parametrize("chunk", [1, 4, 8])
def test_backbone_shapes_and_gradients(backbone: str, chunk: int) -> None:
    torch.manual_seed(0)
    cfg = PolicyConfig(backbone=backbone, obs_horizon=2, chunk=chunk, execute=1, **SMALL)
    net = make_backbone(cfg, 5, 7)
    x, t, cond = torch.randn(3, chunk, 7), torch.tensor([0, 9, 19]), torch.randn(3, 2 * 5)
    eps = net(x, t, cond)
    assert eps.shape == (3, chunk, 7)
    eps.square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert sum(p.grad.abs().sum().item() for p in net.parameters()) > 0
    with torch.no_grad():  # the output depends on the timestep and on the condition
        assert not torch.allclose(net(x, t, cond), net(x, t.flip(0), cond))
        assert not torch.allclose(net(x, t, cond), net(x, t, cond + 1))


# ---------------------------------------------------------------- sampling and log-probabilities


def test_chain_log_prob_ratio_is_exactly_one() -> None:
    policy = _fitted("mlp", obs_horizon=2)
    cond = torch.randn(8, 2, 6)
    with torch.inference_mode():
        actions, chain = policy.sample(cond, generator=torch.Generator().manual_seed(0), min_std=0.1, noise_clip=3.0,
                                       return_chain=True)
        old = policy.chain_log_prob(cond, chain, min_std=0.1)
    assert chain.shape == (8, K + 1, 4, 3) and old.shape == (8, K)
    torch.testing.assert_close(actions, policy.to_actions(chain[:, -1]))
    policy.train()  # as in a PPO update: train mode, autograd on
    new = policy.chain_log_prob(cond, chain.clone(), min_std=0.1)
    assert new.requires_grad
    ratio = torch.exp(new - old)
    assert torch.equal(ratio, torch.ones_like(ratio))
    new.mean().backward()
    assert all(p.grad is not None for p in policy.net.parameters())


def test_step_distribution_loop_reproduces_the_chain() -> None:
    """The RL pattern: run the steps in a loop over `timesteps` (frozen copy for the first K-K')."""
    policy = _fitted("mlp")
    frozen = _fitted("mlp")
    frozen.load_state_dict(policy.state_dict())
    cond = torch.randn(4, 1, 6)
    _, chain = policy.sample(cond, generator=torch.Generator().manual_seed(3), min_std=0.1, noise_clip=2.0,
                             return_chain=True)
    gen = torch.Generator().manual_seed(3)
    cond_n = policy.encode_cond(cond)
    x = torch.randn(4, 4, 3, generator=gen)
    ft = 5
    with torch.no_grad():
        for i, t in enumerate(policy.timesteps.tolist()):
            model = frozen if i < K - ft else policy
            mean, std = model.step_distribution(x, t, cond_n, min_std=0.1)
            z = torch.randn(x.shape, generator=gen).clamp(-2.0, 2.0)
            x = mean + std * z
            torch.testing.assert_close(x, chain[:, i + 1], atol=0, rtol=0)
            lp = policy.step_log_prob(chain[:, i], chain[:, i + 1], t, cond_n, min_std=0.1)
            expect = (-0.5 * z ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).mean(dim=(1, 2))
            torch.testing.assert_close(lp, expect, atol=1e-4, rtol=1e-4)
    mean, std = policy.step_distribution(x, 0, cond_n)
    assert std.shape == mean.shape and std.max().item() == pytest.approx(1e-10)
    assert policy.step_distribution(x, 0, cond_n, min_std=0.1)[1].min().item() == pytest.approx(0.1)


def test_ddim_sampling_and_act() -> None:
    policy = _fitted("unet1d", ddim_steps=5)
    cond = torch.randn(3, 1, 6)
    actions, chain = policy.sample(cond, generator=torch.Generator().manual_seed(0), ddim_steps=5, return_chain=True)
    assert actions.shape == (3, 4, 3) and chain.shape == (3, 6, 4, 3)
    lo, hi = policy.action_norm.low, policy.action_norm.high
    assert (actions >= lo - 1e-5).all() and (actions <= hi + 1e-5).all()
    out = policy.act(cond.numpy())
    assert isinstance(out, np.ndarray) and out.shape == (3, 4, 3) and out.dtype == np.float32
    with pytest.raises(ValueError, match=r"cond must have shape \(B, 1, 6\)"):
        policy.act(np.zeros((3, 6), np.float32))


def test_bimodal_demos_diffusion_keeps_both_modes_gaussian_averages() -> None:
    n, cond_dim, action_dim, chunk = 512, 8, 7, 4
    cond = np.repeat(np.random.default_rng(0).standard_normal((1, 1, cond_dim)).astype(np.float32), n, axis=0)
    side = np.where(np.arange(n) % 2 == 0, -0.8, 0.8).astype(np.float32)
    actions = np.broadcast_to(side[:, None, None], (n, chunk, action_dim)).copy()
    test_cond = torch.as_tensor(cond[:200])
    for backbone in ("mlp", "gaussian"):
        cfg = PolicyConfig(backbone=backbone, hidden=[256, 256], chunk=chunk, epochs=100, batch=64, lr=1e-2,
                           lr_final=1e-3, ema_start_epoch=50, ema_decay=0.95)
        policy = build_policy(cfg, cond_dim, action_dim, seed=0)
        info = train_policy(policy, cond, actions, cfg, seed=0)
        assert len(info["losses"]) == 100 and info["ema"]
        samples = policy.sample(test_cond, generator=torch.Generator().manual_seed(0))
        near_left = ((samples + 0.8).abs().amax(dim=(1, 2)) < 0.3).float().mean().item()
        near_right = ((samples - 0.8).abs().amax(dim=(1, 2)) < 0.3).float().mean().item()
        if backbone == "mlp":
            assert near_left >= 0.2 and near_right >= 0.2, (near_left, near_right)
        else:
            assert samples.abs().max().item() < 0.2 and near_left == near_right == 0.0


# ---------------------------------------------------------------- data, training, checkpoints


def test_make_chunks_pads_both_ends() -> None:
    feats = [np.arange(3, dtype=np.float32)[:, None] * [1, 10], np.array([[7.0, 70.0]], np.float32)]
    acts = [np.arange(3, dtype=np.float32)[:, None] + 100, np.array([[5.0]], np.float32)]
    cond, actions = make_chunks(feats, acts, obs_horizon=2, chunk=3)
    assert cond.shape == (4, 2, 2) and actions.shape == (4, 3, 1) and cond.dtype == np.float32
    assert cond[:, :, 0].tolist() == [[0, 0], [0, 1], [1, 2], [7, 7]]
    assert actions[:, :, 0].tolist() == [[100, 101, 102], [101, 102, 102], [102, 102, 102], [5, 5, 5]]
    with pytest.raises(ValueError, match="episode 0"):
        make_chunks([np.zeros((3, 2))], [np.zeros((2, 1))], 1, 1)


def test_train_policy_lr_schedule_and_no_ema_before_start() -> None:
    cfg = PolicyConfig(epochs=3, batch=16, ema_start_epoch=3, lr=1e-3, lr_final=1e-4, **SMALL)
    policy = build_policy(cfg, 6, 3, seed=0)
    seen: list[tuple[int, float]] = []
    gen = torch.Generator().manual_seed(0)
    cond, actions = torch.randn(40, 1, 6, generator=gen), torch.rand(40, 4, 3, generator=gen)
    info = train_policy(policy, cond, actions, cfg, seed=0, on_epoch=lambda e, loss: seen.append((e, loss)))
    assert info["steps"] == 9 and not info["ema"] and [e for e, _ in seen] == [0, 1, 2]
    assert info["final_loss"] == seen[-1][1] and not policy.training
    torch.testing.assert_close(policy.action_norm.high, actions.reshape(-1, 3).max(0).values)


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer", "gaussian"])
def test_checkpoint_round_trip_gives_identical_samples(backbone: str, tmp_path) -> None:
    policy = _fitted(backbone, obs_horizon=2)
    path = tmp_path / "policy.pt"
    torch.save(policy_checkpoint(policy, policy.cfg, 6, 3), path)
    loaded = load_policy(path, "cpu")
    assert type(loaded) is type(policy) and loaded.cfg == policy.cfg
    cond = torch.randn(5, 2, 6)
    kwargs = {} if backbone == "gaussian" else {"min_std": 0.05}
    a = policy.sample(cond, generator=torch.Generator().manual_seed(7), **kwargs)
    b = loaded.sample(cond, generator=torch.Generator().manual_seed(7), **kwargs)
    assert torch.equal(a, b)


def test_config_checks_ddim_steps() -> None:
    with pytest.raises(ValueError, match="ddim_steps"):
        PolicyConfig(ddim_steps=30)
    with pytest.raises(ValueError, match="transformer_heads"):
        PolicyConfig(transformer_dim=30, transformer_heads=4)


def test_a_per_dimension_clip_bounds_each_part_of_x0() -> None:
    bound = torch.tensor([1.0, 5.0])
    sched = NoiseSchedule(10, "cosine", clip=bound)
    assert "clip" in dict(sched.named_buffers()) and "clip" not in sched.state_dict()  # follows .to(), not saved
    x, eps = torch.zeros(3, 4, 2), torch.full((3, 4, 2), -100.0)  # x_0 far above both bounds
    x0 = sched.ddim_step(x, 9, -1, eps)  # the last step returns the clipped x_0
    assert torch.allclose(x0, bound.expand(3, 4, 2))


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer"])
def test_a_chain_computes_the_condition_once_with_the_same_result(backbone: str) -> None:
    """denoise(x, t, condition(cond)) is forward(x, t, cond); the MLP's split input layer is its concat form."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    cfg = PolicyConfig(backbone=backbone, chunk=4, execute=4, hidden=[64, 64], unet_dims=[16, 32], transformer_dim=32)
    net = make_backbone(cfg, cond_dim=12, action_dim=3)
    x, t, cond = torch.randn(5, 4, 3), torch.randint(0, 20, (5,)), torch.randn(5, 12)
    ctx = net.condition(cond)
    assert torch.equal(net.denoise(x, t, ctx), net(x, t, cond))
    if backbone == "mlp":  # the input layer on concat(x, t-embedding, cond), as before the split
        concat = F.linear(torch.cat([x.flatten(1), net.time(t), cond], -1), net.net.inp.weight, net.net.inp.bias)
        assert torch.allclose(net.net.after_input(concat).reshape(x.shape), net(x, t, cond), atol=1e-5)

"""Pins of building blocks whose arithmetic the end-to-end tests cannot see: FiLM conditioning, the EMAs,
the world model's KL balancing and free nats, and fine-tuning's behaviour-cloning pull."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, kl_divergence

from diwa.config import FinetuneConfig, PolicyConfig, WorldModelConfig
from diwa.data.hdf5 import Episode
from diwa.language.train import _ema_update
from diwa.policy import build_policy
from diwa.policy.backbones import FiLMResBlock, UNet1DDenoiser
from diwa.policy.train import make_ema
from diwa.rl.ppo import DiffusionPPO
from diwa.world_model.rssm import State
from diwa.world_model.train import build_world_model, fit_normalizers


# ---------------------------------------------------------------- FiLM


def test_film_changes_only_a_per_channel_scale_and_bias() -> None:
    """Another conditioning vector maps the second conv block's input by h -> a_c h + b_c per channel c,
    the same at every time step; the first block and the skip path do not see the conditioning."""
    torch.manual_seed(0)
    block = FiLMResBlock(3, 6, film_dim=5)
    x = torch.randn(2, 3, 9)  # (B, C_in, L)
    seen: list[torch.Tensor] = []
    block.block2.register_forward_hook(lambda _m, inputs, _out: seen.append(inputs[0].detach()))
    c1, c2 = torch.randn(2, 5), torch.randn(2, 5)
    with torch.no_grad():
        block(x, c1)
        block(x, c2)
    h1, h2 = seen  # (B, C, L) each
    ones = torch.ones_like(h1)
    design = torch.stack([h1, ones], -1)  # (B, C, L, 2): fit h2 = a h1 + b along L per (row, channel)
    coef = torch.linalg.lstsq(design, h2.unsqueeze(-1)).solution  # (B, C, 2, 1)
    fitted = (design @ coef).squeeze(-1)
    torch.testing.assert_close(fitted, h2, atol=1e-5, rtol=1e-5)
    a, b = coef[..., 0, 0], coef[..., 1, 0]  # (B, C)
    assert (a - 1).abs().max() > 1e-3 and b.abs().max() > 1e-3  # the new conditioning did change both
    s1, b1 = block.film(c1).chunk(2, dim=1)  # (B, C) the scale and bias of c1
    s2, b2 = block.film(c2).chunk(2, dim=1)
    torch.testing.assert_close(a, (1 + s2) / (1 + s1), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b, b2 - a * b1, atol=1e-4, rtol=1e-4)


def test_unet_sees_time_and_conditioning_only_through_film() -> None:
    """With every FiLM layer's weights at zero, the U-Net's output ignores t and the conditioning."""
    torch.manual_seed(0)
    net = UNet1DDenoiser(action_dim=2, chunk=4, cond_dim=3, dims=(8, 16), time_dim=8)
    x = torch.randn(2, 4, 2)  # (B, Ta, A)
    t, cond = torch.tensor([0, 5]), torch.randn(2, 3)
    with torch.no_grad():
        assert not torch.allclose(net(x, t, cond), net(x, t + 3, -cond))  # trained FiLM: both matter
        for module in net.modules():
            if isinstance(module, FiLMResBlock):
                module.film[1].weight.zero_()
                module.film[1].bias.zero_()
        torch.testing.assert_close(net(x, t, cond), net(x, t + 3, -cond), atol=0, rtol=0)


# ---------------------------------------------------------------- EMAs


def test_policy_ema_copies_first_then_averages_weights_and_buffers() -> None:
    """make_ema: the first update copies; then ema = d ema + (1 - d) param, buffers included."""
    net = torch.nn.Linear(2, 1)
    net.register_buffer("stat", torch.tensor([1.0]))
    ema = make_ema(net, 0.9)
    with torch.no_grad():
        net.weight.fill_(1.0)
        ema.update_parameters(net)
        torch.testing.assert_close(ema.module.weight, torch.ones(1, 2))
        net.weight.fill_(3.0)
        net.stat.fill_(5.0)
        ema.update_parameters(net)
    torch.testing.assert_close(ema.module.weight, torch.full((1, 2), 0.9 * 1.0 + 0.1 * 3.0))
    torch.testing.assert_close(ema.module.stat, torch.tensor([0.9 * 1.0 + 0.1 * 5.0]))


def test_planner_ema_lerps_parameters_and_copies_buffers() -> None:
    """The planner's EMA: e <- decay e + (1 - decay) m for parameters; buffers (normalisers) are copied."""
    ema, model = torch.nn.Linear(1, 1, bias=False), torch.nn.Linear(1, 1, bias=False)
    for m, w, s in ((ema, 2.0, 0.0), (model, 4.0, 7.0)):
        m.register_buffer("stat", torch.tensor([s]))
        with torch.no_grad():
            m.weight.fill_(w)
    decay = min(0.995, (1 + 3) / (10 + 3))  # the warm-up at step 3 (train_planner's schedule)
    _ema_update(ema, model, decay)
    torch.testing.assert_close(ema.weight, torch.tensor([[decay * 2.0 + (1 - decay) * 4.0]]))
    torch.testing.assert_close(ema.stat, torch.tensor([7.0]))


# ---------------------------------------------------------------- KL balancing and free nats


def _world_model_and_states(free_kl_rows: bool = False):
    """A tiny world model whose rssm.observe returns fixed leaf logits, and one batch (obs, actions, is_first)."""
    cfg = WorldModelConfig(deter=8, stoch=3, classes=4, hidden=16, batch=2, seq_len=5, steps=1)
    rng = np.random.default_rng(0)
    episodes = [Episode(obs={"proprio": rng.normal(size=(5, 2)).astype(np.float32),
                             "scene": rng.normal(size=(5, 3)).astype(np.float32)},
                        actions=rng.uniform(-1, 1, (5, 2)).astype(np.float32), states=np.zeros((5, 1)))
                for _ in range(2)]
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, cfg)
    fit_normalizers(model, episodes)
    obs = {k: torch.from_numpy(np.stack([e.obs[k] for e in episodes])) for k in ("proprio", "scene")}
    actions = torch.from_numpy(np.stack([e.actions for e in episodes]))  # (B, T, A)
    is_first = torch.zeros(2, 5, dtype=torch.bool)
    gen = torch.Generator().manual_seed(1)
    raw_post = torch.randn(2, 5, 3, 4, generator=gen).requires_grad_(True)  # (B, T, stoch, classes)
    raw_prior = torch.randn(2, 5, 3, 4, generator=gen).requires_grad_(True)
    h, z = torch.randn(2, 5, 8, generator=gen), torch.randn(2, 5, 12, generator=gen)

    def observe(embeds, acts, first, state=None, sample=True):  # noqa: ANN001, ANN202 (rssm.observe's signature)
        post = State(h, z, torch.log_softmax(raw_post, -1))
        prior = State(h, z, torch.log_softmax(raw_prior, -1))
        return post, prior

    model.rssm.observe = observe
    return model, (obs, actions, is_first), raw_post, raw_prior


def _hand_kl(raw_post: torch.Tensor, raw_prior: torch.Tensor) -> torch.Tensor:
    """KL(post || prior) per frame (B, T), summed over latents, by torch.distributions."""
    return kl_divergence(Categorical(logits=raw_post), Categorical(logits=raw_prior)).sum(-1)


@pytest.mark.parametrize("balance", [0.0, 0.8, 1.0])
def test_kl_balancing_routes_the_gradients_and_free_nats_floor_each_frame(balance: float) -> None:
    """loss = kl_scale (b max(KL_dyn, f) + (1 - b) max(KL_rep, f)) with the reconstruction off: the value
    is kl_scale * mean(max(KL, f)); the prior's logits get b of the gradient, the posterior's 1 - b, and
    frames whose KL is below the free nats get none."""
    model, batch, raw_post, raw_prior = _world_model_and_states()
    kl = _hand_kl(raw_post, raw_prior)  # (B, T)
    free = float(kl.detach().median())  # half the frames are free
    loss, terms, _ = model.loss(*batch, kl_balance=balance, kl_scale=0.5, free_nats=free, recon_scale=0.0)
    torch.testing.assert_close(loss, 0.5 * kl.clamp_min(free).mean())
    torch.testing.assert_close(terms["kl_dyn"], kl.mean())
    g_post, g_prior = torch.autograd.grad(loss, [raw_post, raw_prior])
    w_post, w_prior = torch.autograd.grad(0.5 * kl.clamp_min(free).mean(), [raw_post, raw_prior])
    torch.testing.assert_close(g_prior, balance * w_prior)
    torch.testing.assert_close(g_post, (1 - balance) * w_post)
    below = kl.detach() < free  # (B, T)
    assert below.any() and g_prior[below].abs().max() == 0 and g_post[below].abs().max() == 0


# ---------------------------------------------------------------- the behaviour-cloning pull


def _ppo(bc_alpha: float) -> DiffusionPPO:
    """A tiny DDPM policy (K = 6, 3 fine-tuned steps) whose tuned copy is pushed away from its frozen base."""
    cfg = PolicyConfig(hidden=[32, 32], time_dim=16, denoising_steps=6, chunk=2, execute=2)
    policy = build_policy(cfg, 4, 2, seed=0)
    gen = torch.Generator().manual_seed(100)
    policy.fit_normalizers(torch.randn(256, 1, 4, generator=gen), torch.rand(256, 2, 2, generator=gen) * 2 - 1)
    ft = FinetuneConfig(ft_denoising_steps=3, critic_hidden=[16], minibatch=64, update_epochs=5, actor_lr=1e-3,
                        bc_alpha=bc_alpha, target_kl=None)
    ppo = DiffusionPPO(policy, ft)
    with torch.no_grad():
        for p in ppo.policy.net.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    return ppo


def _drift(ppo: DiffusionPPO, cond: torch.Tensor) -> float:
    """Mean |tuned - base| of the fine-tuned denoising steps' means, on chains the base draws."""
    cond_n = ppo.base.encode_cond(cond)
    chain = ppo.sample(cond, torch.Generator().manual_seed(5), use_base=True).chain  # (B, K'+1, Ta, A)
    gaps = []
    with torch.no_grad():
        for i, t in enumerate(ppo.ft_timesteps):
            tuned, _ = ppo.policy.step_distribution(chain[:, i], t, cond_n, ppo.cfg.min_std)
            base, _ = ppo.base.step_distribution(chain[:, i], t, cond_n, ppo.cfg.min_std)
            gaps.append((tuned - base).abs().mean().item())
    return sum(gaps) / len(gaps)


@pytest.mark.parametrize("bc_alpha", [0.0, 1.0])
def test_bc_term_pulls_the_tuned_policy_back_to_its_base(bc_alpha: float) -> None:
    """With zero advantages the PPO term has no gradient: only the BC term moves the actor, toward the base."""
    ppo = _ppo(bc_alpha)
    cond = torch.randn(128, 1, 4, generator=torch.Generator().manual_seed(0))
    before = _drift(ppo, cond)
    sample = ppo.sample(cond, torch.Generator().manual_seed(1))
    for i in range(3):
        ppo.update(cond, sample.chain, sample.log_probs, torch.zeros(128), torch.zeros(128),
                   generator=torch.Generator().manual_seed(2 + i))
    after = _drift(ppo, cond)
    if bc_alpha == 0.0:
        assert after == pytest.approx(before, rel=1e-6)
    else:
        assert after < 0.7 * before, (before, after)

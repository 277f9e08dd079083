"""PPO over the denoising chain of a diffusion policy (DPPO), as DiWA runs it inside a world model.

Each decision is a chain of K denoising steps. The first K - K' are run by a frozen copy of the
base policy; the last K' are Gaussian "actions" of the policy being tuned, with std floored at
`min_std` and noise clipped to ±`noise_clip`. PPO treats every fine-tuned denoising step as a
sample: the chunk's advantage, discounted by `denoise_gamma` for each denoising step before the
last, a clip range that grows from `clip_base` at the first fine-tuned step to `clip` at the
last, a critic on the world-model features, approximate-KL early stopping, and a behaviour-
cloning term: the tuned policy's log-likelihood of chains sampled by the frozen base policy.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn

from diwa.config import FinetuneConfig
from diwa.guards import check_finite_loss
from diwa.nn import mlp
from diwa.policy.backbones import Mish
from diwa.policy.diffusion import DiffusionPolicy

NAME = "fine-tuning"  # how a NaN/Inf loss names this training


@dataclass
class ChainSample:
    """One batch of decisions: the executed chunk and the fine-tuned part of the chain."""

    actions: torch.Tensor  # (B, Ta, A) data units, executed
    chain: torch.Tensor  # (B, K'+1, Ta, A) normalised: input of the first fine-tuned step ... x_0
    log_probs: torch.Tensor  # (B, K') per fine-tuned step, averaged over Ta and A


class Critic(nn.Module):
    """V(features): an MLP on the flattened, normalised condition (the policy's own feature normaliser)."""

    def __init__(self, in_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(in_dim, hidden, 1, act=Mish)

    def forward(self, cond_n: torch.Tensor) -> torch.Tensor:
        """Values (B,) of normalised conditions (B, To*D)."""
        return self.net(cond_n).squeeze(-1)


def clip_schedule(ft_steps: int, clip_base: float, clip: float, rate: float) -> torch.Tensor:
    """PPO clip per fine-tuned denoising step (K',), growing exponentially from clip_base to clip."""
    if ft_steps == 1:
        return torch.tensor([clip])
    x = torch.linspace(0.0, 1.0, ft_steps)
    growth = (torch.exp(rate * x) - 1) / (math.exp(rate) - 1) if rate > 0 else x
    return clip_base + (clip - clip_base) * growth


class DiffusionPPO:
    """The tuned policy, its frozen base, the critic and their optimisers; `sample` acts, `update` learns."""

    def __init__(self, policy: DiffusionPolicy, cfg: FinetuneConfig, device: torch.device | str = "cpu") -> None:
        if not isinstance(policy, DiffusionPolicy):
            raise TypeError(f"fine-tuning needs a diffusion policy, got {type(policy).__name__}")
        if cfg.ft_denoising_steps > policy.steps:
            raise ValueError(f"finetune.ft_denoising_steps ({cfg.ft_denoising_steps}) must be <= "
                             f"policy.denoising_steps ({policy.steps})")
        self.cfg, self.device = cfg, torch.device(device)
        self.policy = policy.to(self.device).train()
        self.base = copy.deepcopy(policy).eval().requires_grad_(False)
        self.ft_steps = cfg.ft_denoising_steps
        self.critic = Critic(policy.obs_horizon * policy.cond_dim, list(cfg.critic_hidden)).to(self.device)
        self.actor_opt = torch.optim.AdamW(self.policy.net.parameters(), lr=cfg.actor_lr, weight_decay=0.0)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic_lr, weight_decay=0.0)
        self.clips = clip_schedule(self.ft_steps, cfg.clip_base, cfg.clip, cfg.clip_rate).to(self.device)
        k = torch.arange(self.ft_steps, device=self.device)
        self.denoise_discount = cfg.denoise_gamma ** (self.ft_steps - 1 - k).float()  # (K',) 1 at the last step
        self.ft_timesteps = policy.timesteps[-self.ft_steps:].tolist()
        self.updates = 0  # minibatch updates so far, the step a NaN/Inf loss is reported at

    # ------------------------------------------------------------------------------------- acting
    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None,
               use_base: bool = False) -> ChainSample:
        """Run the chain for raw features (B, To, D): frozen base first, then the tuned policy (or the base)."""
        cfg, base = self.cfg, self.base
        tuned = self.base if use_base else self.policy
        cond_n = base.encode_cond(cond)
        ctxs = {id(net): net.net.condition(cond_n) for net in (base, tuned)}  # once per chain, not per step
        x = base._noise((cond_n.shape[0], base.chunk, base.action_dim), generator)
        split = base.steps - self.ft_steps
        chain, log_probs = [], []
        for i, t in enumerate(base.timesteps.tolist()):
            net = base if i < split else tuned
            mean, std = net.step_distribution(x, t, cond_n, cfg.min_std, ctxs[id(net)])
            if i == split:
                chain.append(x)
            x_next = mean + std * base._noise(tuple(x.shape), generator, cfg.noise_clip)
            if i >= split:
                chain.append(x_next)
                log_probs.append(_gaussian_log_prob(x_next, mean, std))
            x = x_next
        return ChainSample(actions=base.to_actions(x), chain=torch.stack(chain, 1), log_probs=torch.stack(log_probs, 1))

    def chain_log_probs(self, cond_n: torch.Tensor, chain: torch.Tensor, policy: DiffusionPolicy | None = None,
                        steps: torch.Tensor | None = None, ctx: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probs (B, K') of the fine-tuned transitions of `chain` (B, K'+1, Ta, A), and their stds (B, K').

        With `steps` (B,) only that one transition per sample is evaluated: returns (B,) each. ctx: the
        policy's `net.condition(cond_n)`, if the caller already has it.
        """
        policy = policy or self.policy
        ctx = policy.net.condition(cond_n) if ctx is None else ctx
        ts = torch.tensor(self.ft_timesteps, device=self.device)
        if steps is not None:
            rows = torch.arange(len(chain), device=chain.device)
            x_t, x_prev = chain[rows, steps], chain[rows, steps + 1]
            mean, std = policy.step_distribution(x_t, ts[steps], cond_n, self.cfg.min_std, ctx)
            return _gaussian_log_prob(x_prev, mean, std), std.mean((1, 2))
        outs = [policy.step_distribution(chain[:, i], t, cond_n, self.cfg.min_std, ctx)
                for i, t in enumerate(self.ft_timesteps)]
        logp = torch.stack([_gaussian_log_prob(chain[:, i + 1], m, s) for i, (m, s) in enumerate(outs)], 1)
        return logp, torch.stack([s.mean((1, 2)) for _, s in outs], 1)

    @torch.no_grad()
    def value(self, cond: torch.Tensor) -> torch.Tensor:
        """Critic values (B,) of raw features (B, To, D)."""
        return self.critic(self.base.encode_cond(cond))

    # ------------------------------------------------------------------------------------- learning
    def update(self, cond: torch.Tensor, chain: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor,
               returns: torch.Tensor, *, actor: bool = True, generator: torch.Generator | None = None) -> dict[str, float]:
        """PPO epochs over (decision, fine-tuned step) samples; cond (N, To, D), chain (N, K'+1, Ta, A),
        old_log_probs (N, K'), advantages and returns (N,). `actor=False` trains the critic only (warm-up).
        A NaN/Inf loss is a NonFiniteError."""
        cfg = self.cfg
        n, k = chain.shape[0], self.ft_steps
        cond_n = self.base.encode_cond(cond)  # the normaliser is frozen: same for base and tuned
        # BC targets: one chain of the frozen base per decision, drawn once per update (not per minibatch).
        base_chain = self.sample(cond, generator=generator, use_base=True).chain if cfg.bc_alpha > 0 else None
        total = n * k
        mb = min(cfg.minibatch, total)
        stats: dict[str, list[float]] = {"policy_loss": [], "value_loss": [], "bc_loss": [], "approx_kl": [],
                                         "clip_fraction": [], "ratio": [], "std": []}
        stopped_epoch = cfg.update_epochs
        for epoch in range(cfg.update_epochs):
            order = torch.randperm(total, generator=generator).to(self.device)
            kls = []
            for lo in range(0, total, mb):
                idx = order[lo: lo + mb]
                self.updates += 1
                sample, step = idx // k, idx % k
                returns_mb, c = returns[sample], cond_n[sample]
                value_loss = 0.5 * (self.critic(c) - returns_mb).pow(2).mean()
                value_item = value_loss.item()
                check_finite_loss(NAME, self.updates, {"value": value_item}, "lower finetune.critic_lr?")
                self.critic_opt.zero_grad(set_to_none=True)
                value_loss.backward()
                self.critic_opt.step()
                stats["value_loss"].append(value_item)
                if not actor:
                    continue
                adv = advantages[sample]
                if len(adv) > 1:  # normalised per minibatch (DPPO's default)
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                adv = adv * self.denoise_discount[step]
                ctx = self.policy.net.condition(c)  # shared by the tuned chain and the BC targets
                new_logp, std = self.chain_log_probs(c, chain[sample], steps=step, ctx=ctx)
                log_ratio = new_logp - old_log_probs[sample, step]
                ratio = log_ratio.exp()
                clip = self.clips[step]
                policy_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
                loss, terms = policy_loss, {"policy": policy_loss}
                if cfg.bc_alpha > 0:
                    bc_logp, _ = self.chain_log_probs(c, base_chain[sample], steps=step, ctx=ctx)
                    bc_loss = -bc_logp.mean()
                    loss = loss + cfg.bc_alpha * bc_loss
                    stats["bc_loss"].append(bc_loss.item())
                    terms["bc"] = stats["bc_loss"][-1]
                check_finite_loss(NAME, self.updates, terms, "lower finetune.actor_lr?")
                self.actor_opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.net.parameters(), 1.0)
                self.actor_opt.step()
                with torch.no_grad():
                    kl = float(((ratio - 1) - log_ratio).mean())
                    kls.append(kl)
                    stats["policy_loss"].append(policy_loss.item())
                    stats["approx_kl"].append(kl)
                    stats["clip_fraction"].append(float(((ratio - 1).abs() > clip).float().mean()))
                    stats["ratio"].append(float(ratio.mean()))
                    stats["std"].append(float(std.mean()))
            if actor and cfg.target_kl is not None and kls and sum(kls) / len(kls) > cfg.target_kl:
                stopped_epoch = epoch + 1
                break
        out = {key: (sum(v) / len(v) if v else float("nan")) for key, v in stats.items()}
        out["epochs"] = float(stopped_epoch if actor else cfg.update_epochs)
        return out


def _gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, std) averaged over chunk and action dims: (B, Ta, A) -> (B,)."""
    return (-0.5 * ((x - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).mean((1, 2))

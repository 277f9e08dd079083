"""RSSM world model (DreamerV3-style): GRU deterministic state, categorical latents, KL balancing.

State at step t: h_t (deterministic, GRU) and z_t (stoch x classes one-hots, flattened).
h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}]); prior p(z_t | h_t); posterior q(z_t | h_t, e_t).
Features are concat(h_t, z_t). Frame t holds the observation before action t.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from diwa.world_model.networks import ImageDecoder, ImageEncoder, VectorNormalizer, mlp


@dataclass
class State:
    """A batch of RSSM states."""

    h: torch.Tensor  # (B, deter)
    z: torch.Tensor  # (B, stoch * classes)
    logits: torch.Tensor | None = None  # (B, stoch, classes), of the distribution z came from

    def features(self) -> torch.Tensor:
        """concat(h, z)."""  # (B, deter + stoch * classes)
        return torch.cat([self.h, self.z], -1)


def stack_states(states: list[State]) -> State:
    """Stack per-step states along a new time axis 1."""
    logits = None if states[0].logits is None else torch.stack([s.logits for s in states], 1)
    return State(torch.stack([s.h for s in states], 1), torch.stack([s.z for s in states], 1), logits)


class RSSM(nn.Module):
    """Recurrent state-space model with categorical latents and straight-through gradients."""

    def __init__(self, embed_dim: int, action_dim: int, deter: int, stoch: int, classes: int, hidden: int,
                 unimix: float = 0.01, embed_initial: bool = False) -> None:
        super().__init__()
        self.deter, self.stoch, self.classes, self.unimix = deter, stoch, classes, unimix
        # An episode's first deterministic state from its first embedding (else zeros): the categorical z alone
        # encodes a first frame only coarsely, h carries continuous detail
        self.initial_net = nn.Linear(embed_dim, deter) if embed_initial else None
        self.img_in = nn.Sequential(nn.Linear(stoch * classes + action_dim, hidden), nn.LayerNorm(hidden), nn.SiLU())
        self.gru = nn.GRUCell(hidden, deter)
        self.prior_net = mlp(deter, hidden, stoch * classes, layers=1)
        self.post_net = mlp(deter + embed_dim, hidden, stoch * classes, layers=1)

    @property
    def feat_dim(self) -> int:
        """Size of concat(h, z)."""
        return self.deter + self.stoch * self.classes

    def initial(self, batch: int, device: torch.device) -> State:
        """The all-zero state that episodes start from."""
        return State(torch.zeros(batch, self.deter, device=device),
                     torch.zeros(batch, self.stoch * self.classes, device=device))

    def split_features(self, feat: torch.Tensor) -> State:
        """State from features concat(h, z)."""
        return State(feat[..., : self.deter], feat[..., self.deter:])

    def _logits(self, raw: torch.Tensor) -> torch.Tensor:
        probs = raw.reshape(*raw.shape[:-1], self.stoch, self.classes).softmax(-1)
        probs = (1 - self.unimix) * probs + self.unimix / self.classes  # 1% uniform mix keeps KL finite
        return probs.log()

    def _draw(self, logits: torch.Tensor, sample: bool) -> torch.Tensor:
        probs = logits.exp()
        index = torch.distributions.Categorical(probs=probs).sample() if sample else probs.argmax(-1)
        onehot = F.one_hot(index, self.classes).to(probs.dtype)
        onehot = onehot + probs - probs.detach()  # straight-through gradient
        return onehot.flatten(-2)

    def img_step(self, state: State, action: torch.Tensor, sample: bool = True) -> State:
        """One step of the prior (imagination)."""
        x = self.img_in(torch.cat([state.z, action], -1))
        h = self.gru(x, state.h)
        logits = self._logits(self.prior_net(h))
        return State(h, self._draw(logits, sample), logits)

    def obs_step(self, state: State, prev_action: torch.Tensor, embed: torch.Tensor, is_first: torch.Tensor,
                 sample: bool = True) -> tuple[State, State]:
        """One filtering step: reset where `is_first`, then prior and posterior; returns (post, prior)."""
        keep = (~is_first).to(embed.dtype)[:, None]  # (B, 1)
        h = state.h * keep
        if self.initial_net is not None:
            h = h + (1 - keep) * torch.tanh(self.initial_net(embed))
        state = State(h, state.z * keep)
        prior = self.img_step(state, prev_action * keep, sample)
        logits = self._logits(self.post_net(torch.cat([prior.h, embed], -1)))
        return State(prior.h, self._draw(logits, sample), logits), prior

    def observe(self, embeds: torch.Tensor, actions: torch.Tensor, is_first: torch.Tensor,
                state: State | None = None, sample: bool = True) -> tuple[State, State]:
        """Filter sequences: embeds (B, T, E), actions (B, T, A) taken after each frame, is_first (B, T)."""
        batch, steps = embeds.shape[:2]
        state = state or self.initial(batch, embeds.device)
        prev = torch.cat([torch.zeros_like(actions[:, :1]), actions[:, :-1]], 1)  # a_{t-1}
        posts, priors = [], []
        for t in range(steps):
            state, prior = self.obs_step(state, prev[:, t], embeds[:, t], is_first[:, t], sample)
            posts.append(state)
            priors.append(prior)
        return stack_states(posts), stack_states(priors)

    def imagine(self, state: State, actions: torch.Tensor, sample: bool = True) -> State:
        """Roll the prior forward from `state` with actions (B, H, A); returns H states (B, H, ...)."""
        states = []
        for t in range(actions.shape[1]):
            state = self.img_step(state, actions[:, t], sample)
            states.append(state)
        return stack_states(states)


def categorical_kl(p_logits: torch.Tensor, q_logits: torch.Tensor) -> torch.Tensor:
    """KL(p || q) summed over latents and classes."""  # (...,)
    return (p_logits.exp() * (p_logits - q_logits)).sum((-2, -1))


class WorldModel(nn.Module):
    """Encoders per modality fused into one embedding, the RSSM, and decoders per modality."""

    def __init__(self, obs_shapes: Mapping[str, tuple[int, ...]], action_dim: int, *, deter: int, stoch: int,
                 classes: int, hidden: int, cnn_depth: int = 16, unimix: float = 0.01,
                 embed_initial: bool = False) -> None:
        super().__init__()
        self.obs_shapes = {k: tuple(v) for k, v in obs_shapes.items()}
        self.vector_keys = sorted(k for k, s in self.obs_shapes.items() if len(s) == 1)
        self.image_keys = sorted(k for k, s in self.obs_shapes.items() if len(s) == 3)
        vec_dim = sum(self.obs_shapes[k][0] for k in self.vector_keys)
        self.normalizers = nn.ModuleDict({k: VectorNormalizer(self.obs_shapes[k][0]) for k in self.vector_keys})
        self.vector_encoder = mlp(vec_dim, hidden, hidden) if self.vector_keys else None
        self.image_encoders = nn.ModuleDict(
            {k: ImageEncoder(cnn_depth, self.obs_shapes[k][0]) for k in self.image_keys})
        embed_dim = (hidden if self.vector_keys else 0) + sum(e.out_dim for e in self.image_encoders.values())
        self.rssm = RSSM(embed_dim, action_dim, deter, stoch, classes, hidden, unimix, embed_initial)
        feat = self.rssm.feat_dim
        self.vector_decoders = nn.ModuleDict(
            {k: mlp(feat, hidden, self.obs_shapes[k][0]) for k in self.vector_keys})
        self.image_decoders = nn.ModuleDict(
            {k: ImageDecoder(feat, cnn_depth, self.obs_shapes[k][0]) for k in self.image_keys})

    def embed(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Fused embedding of (B, T, ...) observations."""  # (B, T, E)
        parts = []
        if self.vector_encoder is not None:
            parts.append(self.vector_encoder(torch.cat([self.normalizers[k](obs[k]) for k in self.vector_keys], -1)))
        parts += [self.image_encoders[k](obs[k]) for k in self.image_keys]
        return torch.cat(parts, -1)

    def decode(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predicted observations in their own units (images as floats in [0, 255])."""
        out = {k: self.normalizers[k].inverse(dec(feat)) for k, dec in self.vector_decoders.items()}
        out.update({k: ((dec(feat) + 0.5) * 255).clamp(0, 255) for k, dec in self.image_decoders.items()})
        return out

    def loss(self, obs: Mapping[str, torch.Tensor], actions: torch.Tensor, is_first: torch.Tensor, *,
             kl_balance: float, kl_scale: float, free_nats: float,
             recon_scale: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor], State]:
        """World-model loss on a batch of sequences; returns (loss, terms, posterior states)."""
        post, prior = self.rssm.observe(self.embed(obs), actions, is_first)
        feat = post.features()
        targets = self._targets(obs)
        terms: dict[str, torch.Tensor] = {}
        for k, err in self._recon_errors(feat, targets).items():
            terms[f"recon_{k}"] = err.mean()
        dyn = categorical_kl(post.logits.detach(), prior.logits)  # trains the prior
        rep = categorical_kl(post.logits, prior.logits.detach())  # keeps the posterior predictable
        terms["kl_dyn"] = dyn.mean()
        terms["kl_rep"] = rep.mean()
        kl = kl_balance * dyn.clamp_min(free_nats).mean() + (1 - kl_balance) * rep.clamp_min(free_nats).mean()
        recon = sum(v for k, v in terms.items() if k.startswith("recon_"))
        loss = recon_scale * recon + kl_scale * kl
        terms["loss"] = loss
        return loss, terms, post

    def _targets(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the decoders predict: normalised vectors, images in [-0.5, 0.5]."""
        out = {k: self.normalizers[k](obs[k]) for k in self.vector_keys}
        out.update({k: obs[k].float() / 255.0 - 0.5 for k in self.image_keys})
        return out

    def _recon_errors(self, feat: torch.Tensor, targets: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Squared error per frame, summed over each modality's dims: feat (..., F) -> (...) per key."""
        out = {k: (dec(feat) - targets[k]).pow(2).sum(-1) for k, dec in self.vector_decoders.items()}
        out.update({k: (dec(feat) - targets[k]).pow(2).sum((-3, -2, -1)) for k, dec in self.image_decoders.items()})
        return out

"""LAD's planner: DDPM over latent plans whose denoiser cross-attends to the instruction, CFG, DDIM.

A plan is H steps of (action a_{t+i}, latent state s_{t+i+1}) in normalised units. The latent state
is the world model's feature vector projected on its first `plan_state_dim` principal components
(fitted on the training features), so the planner denoises a few dozen numbers per step rather
than the 512 of concat(h, z). The current state conditions every block by FiLM (with the
timestep). Two denoisers: LAD's temporal U-Net (FiLM on the state, cross-attention to the instruction's
tokens after every level) and a transformer decoder (plan steps cross-attend to state, timestep and
instruction tokens); the transformer is the default, the U-Net learned far slower (docs/experiments.md).
Classifier-free guidance: in training the instruction is replaced by a learned null token with
probability `cond_drop`; at sampling eps = eps_null + w * (eps_text - eps_null).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from diwa.policy.backbones import ConvBlock, FiLMResBlock, Mish, TimeEmbedding, _groups
from diwa.policy.normalizer import MinMaxNormalizer, StandardNormalizer
from diwa.policy.schedule import NoiseSchedule, ddim_timesteps

if TYPE_CHECKING:
    from diwa.config import LanguageConfig

STATE_CLIP = 5.0  # |x_0| bound of a plan's normalised states while sampling (their z-scores rarely exceed 4)


class TextCrossAttention(nn.Module):
    """Residual pre-norm cross-attention: plan positions (B, C, L) attend to text tokens (B, S, E)."""

    def __init__(self, channels: int, text_dim: int, heads: int) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(_groups(channels), channels)
        self.attn = nn.MultiheadAttention(channels, heads, kdim=text_dim, vdim=text_dim, batch_first=True)

    def forward(self, h: torch.Tensor, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        query = self.norm(h).transpose(1, 2)  # (B, L, C)
        out, _ = self.attn(query, text, text, key_padding_mask=~mask, need_weights=False)  # (B, L, C)
        return h + out.transpose(1, 2)


class PlanUNet(nn.Module):
    """eps(x_t, t, state, text): a 1-D U-Net over the plan's H steps, FiLM on (t, state, mean text token),
    cross-attention to the text tokens after every level (the pooled token in FiLM, as Imagen adds it, makes the
    instruction felt from the first steps of training)."""

    def __init__(self, plan_dim: int, state_dim: int, text_dim: int, dims: Sequence[int], heads: int,
                 time_dim: int) -> None:
        super().__init__()
        self.time = TimeEmbedding(time_dim)
        self.state = nn.Sequential(nn.Linear(state_dim, 128), Mish(), nn.Linear(128, 128))
        film = time_dim + 128 + text_dim
        dims = list(dims)
        self.down, self.down_attn, self.downsample = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        ch = plan_dim
        for i, d in enumerate(dims):
            self.down.append(nn.ModuleList([FiLMResBlock(ch, d, film), FiLMResBlock(d, d, film)]))
            self.down_attn.append(TextCrossAttention(d, text_dim, heads))
            if i < len(dims) - 1:
                self.downsample.append(nn.Conv1d(d, d, 3, stride=2, padding=1))
            ch = d
        self.mid = nn.ModuleList([FiLMResBlock(ch, ch, film), FiLMResBlock(ch, ch, film)])
        self.mid_attn = TextCrossAttention(ch, text_dim, heads)
        self.upconv, self.up, self.up_attn = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in reversed(range(len(dims))):
            if i < len(dims) - 1:
                self.upconv.append(nn.Conv1d(ch, dims[i], 3, padding=1))
                ch = dims[i]
            self.up.append(nn.ModuleList([FiLMResBlock(ch + dims[i], dims[i], film), FiLMResBlock(dims[i], dims[i], film)]))
            self.up_attn.append(TextCrossAttention(dims[i], text_dim, heads))
            ch = dims[i]
        self.head = nn.Sequential(ConvBlock(ch, ch), nn.Conv1d(ch, plan_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor, text: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        pooled = (text * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1)  # (B, E')
        c = torch.cat([self.time(t), self.state(state), pooled], dim=-1)  # (B, time + 128 + E')
        h = x.transpose(1, 2)  # (B, P, H)
        skips = []
        for i, ((res_a, res_b), attn) in enumerate(zip(self.down, self.down_attn, strict=True)):
            h = attn(res_b(res_a(h, c), c), text, mask)
            skips.append(h)
            if i < len(self.downsample):
                h = self.downsample[i](h)
        h = self.mid_attn(self.mid[1](self.mid[0](h, c), c), text, mask)
        for j, ((res_a, res_b), attn) in enumerate(zip(self.up, self.up_attn, strict=True)):
            skip = skips.pop()
            if j > 0:
                h = self.upconv[j - 1](F.interpolate(h, size=skip.shape[-1], mode="nearest"))
            h = attn(res_b(res_a(torch.cat([h, skip], dim=1), c), c), text, mask)
        return self.head(h).transpose(1, 2)  # (B, H, P)


class PlanTransformer(nn.Module):
    """eps(x_t, t, state, text): plan-step tokens self-attend and cross-attend to a memory of a timestep
    token, a state token and the instruction's tokens (padding masked), Diffusion Policy's transformer layout."""

    def __init__(self, plan_dim: int, state_dim: int, text_dim: int, horizon: int, d_model: int, heads: int,
                 layers: int, time_dim: int) -> None:
        super().__init__()
        self.time = nn.Sequential(TimeEmbedding(time_dim), nn.Linear(time_dim, d_model))
        self.state = nn.Linear(state_dim, d_model)
        self.text = nn.Linear(text_dim, d_model)
        self.inp = nn.Linear(plan_dim, d_model)
        self.pos = nn.Parameter(0.02 * torch.randn(1, horizon, d_model))
        layer = nn.TransformerDecoderLayer(d_model, heads, 4 * d_model, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, plan_dim))

    def forward(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor, text: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        tokens = self.inp(x) + self.pos[:, :x.shape[1]]  # (B, H, d)
        memory = torch.cat([self.time(t)[:, None], self.state(state)[:, None], self.text(text)], 1)  # (B, 2+S, d)
        keep = torch.cat([torch.ones(x.shape[0], 2, dtype=torch.bool, device=x.device), mask], 1)  # (B, 2+S)
        return self.head(self.decoder(tokens, memory, memory_key_padding_mask=~keep))  # (B, H, P)


def make_plan_denoiser(cfg: LanguageConfig, plan_dim: int, state_dim: int) -> nn.Module:
    """The planner's denoiser named by cfg.backbone (transformer, or LAD's U-Net with cross-attention)."""
    if cfg.backbone == "transformer":
        return PlanTransformer(plan_dim, state_dim, cfg.text_dim, cfg.horizon, cfg.model_dim, cfg.heads,
                               cfg.layers, cfg.time_dim)
    if cfg.backbone == "unet":
        return PlanUNet(plan_dim, state_dim, cfg.text_dim, cfg.unet_dims, cfg.heads, cfg.time_dim)
    raise ValueError(f"no plan denoiser {cfg.backbone!r} (allowed: transformer, unet)")


class LatentPlanner(nn.Module):
    """Instruction + current features -> a plan of H (action, next latent) steps; `bind` makes it a policy."""

    def __init__(self, cfg: LanguageConfig, feature_dim: int, action_dim: int, token_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_dim, self.action_dim, self.token_dim = feature_dim, action_dim, token_dim
        self.horizon, self.state_dim = cfg.horizon, cfg.plan_state_dim
        self.feature_norm = StandardNormalizer(feature_dim)
        self.action_norm = MinMaxNormalizer(action_dim)
        self.register_buffer("basis", torch.eye(feature_dim, self.state_dim))  # (D, k) principal axes
        self.register_buffer("state_scale", torch.ones(self.state_dim))  # std along each axis
        self.text_proj = nn.Sequential(nn.Linear(token_dim, cfg.text_dim), nn.LayerNorm(cfg.text_dim))
        self.null_text = nn.Parameter(0.02 * torch.randn(1, 1, cfg.text_dim))
        bound = torch.cat([torch.ones(action_dim), torch.full((self.state_dim,), STATE_CLIP)])  # (A + k,)
        self.schedule = NoiseSchedule(cfg.denoising_steps, "cosine", clip=bound)
        self.net = make_plan_denoiser(cfg, action_dim + self.state_dim, feature_dim)

    @property
    def device(self) -> torch.device:
        return self.basis.device

    @torch.no_grad()
    def fit_normalizers(self, features: torch.Tensor, actions: torch.Tensor) -> None:
        """Feature z-scores, action min/max and the principal axes of the z-scored features (N, D), (N, A)."""
        if self.state_dim > min(features.shape):
            raise ValueError(f"plan_state_dim {self.state_dim} exceeds the features' rank bound {min(features.shape)}")
        self.feature_norm.fit(features)
        self.action_norm.fit(actions)
        z = self.feature_norm(features.to(self.device))  # (N, D), zero mean
        basis = torch.linalg.svd(z.double(), full_matrices=False).Vh[:self.state_dim].T.float()  # (D, k)
        basis = basis * torch.where(basis.sum(0) < 0, -1.0, 1.0)  # a fixed sign per axis (SVD's is arbitrary)
        self.basis.copy_(basis)
        self.state_scale.copy_((z @ basis).std(0).clamp_min(1e-6))

    def plan_states(self, features: torch.Tensor) -> torch.Tensor:
        """Raw features (..., D) -> normalised plan states (..., k)."""
        return (self.feature_norm(features) @ self.basis) / self.state_scale

    def encode_plan(self, next_features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Raw next features (B, H, D) and actions (B, H, A) -> the normalised plan x_0 (B, H, A + k)."""
        return torch.cat([self.action_norm(actions), self.plan_states(next_features)], dim=-1)

    def encode_text(self, tokens: torch.Tensor, mask: torch.Tensor,
                    drop: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Token embeddings (B, S, E) and mask (B, S) -> projected (B, S, text_dim); rows with drop True -> null."""
        text = self.text_proj(tokens)
        if drop is None:
            return text, mask
        null, null_mask = self.null_instruction(*mask.shape)
        return torch.where(drop[:, None, None], null, text), torch.where(drop[:, None], null_mask, mask)

    def null_instruction(self, batch: int, length: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The learned null instruction (B, S, text_dim) and its mask (B, S): one token, the rest padding."""
        mask = torch.zeros(batch, length, dtype=torch.bool, device=self.device)
        mask[:, 0] = True
        return self.null_text.expand(batch, length, -1), mask

    def loss(self, state: torch.Tensor, next_features: torch.Tensor, actions: torch.Tensor, tokens: torch.Tensor,
             mask: torch.Tensor, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Epsilon MSE for raw current features (B, D), a plan's raw next features (B, H, D) and actions (B, H, A)."""
        x0 = self.encode_plan(next_features, actions)
        batch = x0.shape[0]
        t = torch.randint(0, self.schedule.steps, (batch,), generator=generator, device=self.device)
        noise = torch.randn(x0.shape, generator=generator, device=self.device)
        drop = torch.rand(batch, generator=generator, device=self.device) < self.cfg.cond_drop
        text, text_mask = self.encode_text(tokens, mask, drop)
        eps = self.net(self.schedule.q_sample(x0, t, noise), t, self.feature_norm(state), text, text_mask)
        return F.mse_loss(eps, noise)

    @torch.no_grad()
    def sample(self, state: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor, *, guidance: float | None = None,
               ddim_steps: int | None = None, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """DDIM plans for raw features (B, D) and instructions (B, S, E): actions (B, H, A) in data units and
        the planned normalised states (B, H, k). guidance w: eps_null + w (eps_text - eps_null)."""
        w = self.cfg.guidance if guidance is None else guidance
        batch = state.shape[0]
        s = self.feature_norm(state.to(self.device))
        text, text_mask = self.encode_text(tokens.to(self.device), mask.to(self.device))
        if w != 1.0:  # both passes in one batch: the instruction's rows, then the null instruction's
            null, null_mask = self.null_instruction(*text_mask.shape)
            s, text, text_mask = torch.cat([s, s]), torch.cat([text, null]), torch.cat([text_mask, null_mask])
        x = torch.randn((batch, self.horizon, self.action_dim + self.state_dim), generator=generator,
                        device=self.device)  # (B, H, P)
        ts = ddim_timesteps(self.schedule.steps, ddim_steps or self.cfg.ddim_steps)
        for t, t_prev in zip(ts, [*ts[1:], -1], strict=True):
            tt = torch.full((len(s),), t, dtype=torch.long, device=self.device)
            if w == 1.0:
                eps = self.net(x, tt, s, text, text_mask)
            else:
                eps_text, eps_null = self.net(torch.cat([x, x]), tt, s, text, text_mask).chunk(2)
                eps = eps_null + w * (eps_text - eps_null)
            x = self.schedule.ddim_step(x, t, t_prev, eps)  # x_0 clipped per part (the schedule's bound)
        actions = self.action_norm.inverse(x[..., :self.action_dim].clamp(-1.0, 1.0))
        return actions, x[..., self.action_dim:]

    def bind(self, tokens: torch.Tensor, mask: torch.Tensor, **sample_kwargs) -> Callable[[np.ndarray], np.ndarray]:
        """A rollout ActFn for instructions fixed per env: features (B, 1, D) -> planned actions (B, H, A).

        tokens (B, S, E) and mask (B, S) are row-aligned with the envs; `tokens[:n]` serve a batch of n.
        """
        def act(cond: np.ndarray) -> np.ndarray:
            state = torch.as_tensor(cond[:, -1], dtype=torch.float32, device=self.device)  # (n, D)
            n = state.shape[0]
            actions, _ = self.sample(state, tokens[:n], mask[:n], **sample_kwargs)
            return actions.cpu().numpy()
        return act


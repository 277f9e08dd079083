"""A plain dynamics model on the observed low-dimensional state: (state, action chunk) -> the chunk's frames.

The env's vector observations (proprio, scene) are its state, so an MLP can predict them directly,
a residual from the chunk's first frame, for every frame of the chunk at once (no compounding
within a chunk). On held-out play it forecasts the scene one chunk ahead 4.9x better than the
RSSM's prior (bench/probes/dynamics_probe.py). The RSSM stays the filter: imagined frames are fed to its
posterior, so the policy and the classifier see the features they were trained on.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from diwa.guards import (check_finite_checkpoint, check_finite_loss, check_finite_params, cpu_state_dict,
                         read_checkpoint, rebuilding)
from diwa.nn import mlp


class ChunkDynamics(nn.Module):
    """state (B, S) and actions (B, Ta, A) -> the Ta states after each action (B, Ta, S), as normalised residuals.

    With `periods` (m) the end effector's xyz (state dims position..position+3) also enters as sin/cos at
    each period: an MLP on raw coordinates draws smooth boundaries (spectral bias), and whether the
    gripper meets a 2 cm button or presses the table beside it is a boundary at the centimetre scale.
    """

    def __init__(self, state_dim: int, chunk: int, action_dim: int, hidden: int = 512, layers: int = 3,
                 periods: Sequence[float] = (), position: int = 0) -> None:
        super().__init__()
        self.state_dim, self.chunk, self.action_dim = state_dim, chunk, action_dim
        self.hidden, self.layers = hidden, layers
        self.periods, self.position = [float(p) for p in periods], position
        if any(p <= 0 for p in self.periods):
            raise ValueError(f"periods must be > 0, got {self.periods}")
        if self.periods and not 0 <= position <= state_dim - 3:
            raise ValueError(f"position {position}: the end effector's 3 dims must lie in the {state_dim}-d state")
        self.register_buffer("frequencies", 2 * torch.pi / torch.tensor(self.periods, dtype=torch.float32),
                             persistent=False)  # rebuilt from periods
        raw = state_dim + chunk * action_dim  # the inputs the normalisers see
        self.net = mlp(raw + 6 * len(self.periods), [hidden] * layers, chunk * state_dim, act=nn.SiLU)
        self.register_buffer("x_mean", torch.zeros(raw))
        self.register_buffer("x_std", torch.ones(raw))
        self.register_buffer("d_mean", torch.zeros(chunk * state_dim))
        self.register_buffer("d_std", torch.ones(chunk * state_dim))
        self.register_buffer("low", torch.full((state_dim,), -torch.inf))  # the training states' range per dim
        self.register_buffer("high", torch.full((state_dim,), torch.inf))

    def _inputs(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = (torch.cat([state, actions.flatten(1)], -1) - self.x_mean) / self.x_std  # (B, S + Ta*A)
        if not self.periods:
            return x
        phase = state[:, self.position: self.position + 3, None] * self.frequencies  # (B, 3, P)
        return torch.cat([x, phase.sin().flatten(1), phase.cos().flatten(1)], -1)  # (B, S + Ta*A + 6P)

    def fit_normalisers(self, state: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor) -> None:
        """Per-dim mean and std of inputs and of residuals frames - state (a floor keeps static dims finite),
        and the states' range."""
        x = torch.cat([state, actions.flatten(1)], -1)
        seen = torch.cat([state, frames.flatten(0, 1)])  # (N + N*Ta, S)
        self.low.copy_(seen.amin(0))
        self.high.copy_(seen.amax(0))
        delta = (frames - state[:, None]).flatten(1)
        self.x_mean.copy_(x.mean(0))
        self.x_std.copy_(x.std(0).clamp_min(1e-4))
        self.d_mean.copy_(delta.mean(0))
        self.d_std.copy_(delta.std(0).clamp_min(1e-4))

    def loss(self, state: torch.Tensor, actions: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the normalised residuals of every frame."""
        target = ((frames - state[:, None]).flatten(1) - self.d_mean) / self.d_std
        return (self.net(self._inputs(state, actions)) - target).pow(2).mean()

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The predicted state after each action of the chunk (B, Ta, S), inside the training states' range.

        The range keeps an open-loop rollout from leaving what the data showed: an MLP that never saw
        the gripper pushed against the workspace's edge would otherwise carry it on through, and it
        extrapolates freely out there (it closed a drawer 20 cm beyond the reachable space).
        """
        delta = self.net(self._inputs(state, actions)) * self.d_std + self.d_mean  # (B, Ta*S)
        frames = state[:, None] + delta.view(len(state), self.chunk, self.state_dim)
        return torch.maximum(torch.minimum(frames, self.high), self.low)

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Open loop from state (B, S) through actions (B, L, A), L a multiple of the chunk: the states (B, L, S).

        Each chunk starts from the previous chunk's last predicted frame, as imagination chains them.
        """
        if actions.shape[1] % self.chunk:
            raise ValueError(f"{actions.shape[1]} actions are not whole chunks of {self.chunk}")
        frames = []
        for lo in range(0, actions.shape[1], self.chunk):
            frames.append(self(state, actions[:, lo: lo + self.chunk]))  # (B, Ta, S)
            state = frames[-1][:, -1]
        return torch.cat(frames, 1)

    def predict(self, state: torch.Tensor, actions: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """The frames (B, Ta, S) imagination steps with: forward's (one model has nothing to draw)."""
        return self(state, actions)


class DynamicsEnsemble(nn.Module):
    """Several ChunkDynamics of one state; an imagined env steps each chunk with a member drawn at random.

    MBPO's random member: a policy gains from a model error only where every member makes it, so
    the errors one member makes alone are not worth exploiting. Without `member` the members' mean.
    """

    def __init__(self, members: Sequence[ChunkDynamics]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        shapes = {(m.state_dim, m.chunk, m.action_dim) for m in members}
        if len(shapes) > 1:
            raise ValueError(f"members disagree on (state_dim, chunk, action_dim): {sorted(shapes)}")
        self.members = nn.ModuleList(members)
        self.state_dim, self.chunk, self.action_dim = members[0].state_dim, members[0].chunk, members[0].action_dim

    def __len__(self) -> int:
        return len(self.members)

    def forward(self, state: torch.Tensor, actions: torch.Tensor, member: torch.Tensor | None = None) -> torch.Tensor:
        """Each env's frames (B, Ta, S) from its member (B,) long, or the members' mean when None."""
        if member is None:
            return torch.stack([m(state, actions) for m in self.members]).mean(0)  # (B, Ta, S)
        frames = state.new_empty(len(state), self.chunk, self.state_dim)
        for i, m in enumerate(self.members):  # each member on its own envs only
            rows = member == i
            if bool(rows.any()):
                frames[rows] = m(state[rows], actions[rows])
        return frames

    def predict(self, state: torch.Tensor, actions: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
        """The frames (B, Ta, S) imagination steps with: each env's from a member drawn for it (MBPO)."""
        if len(self.members) == 1:
            return self.members[0](state, actions)
        return self(state, actions, self.draw_member(len(state), generator))

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """ChunkDynamics.rollout with the members' mean: the states (B, L, S) after actions (B, L, A)."""
        return ChunkDynamics.rollout(self, state, actions)  # type: ignore[arg-type]

    def draw_member(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """A random member index per env (n,), on the members' device."""
        return torch.randint(len(self.members), (n,), generator=generator).to(self.members[0].x_mean.device)


def stack_state(obs: Mapping[str, np.ndarray], keys: Sequence[str]) -> np.ndarray:
    """The state as the dynamics model sees it: concat of obs[k] over keys, (..., S) float32."""
    return np.concatenate([np.asarray(obs[k], np.float32) for k in keys], -1)


def state_slices(sizes: Mapping[str, int], keys: Sequence[str]) -> dict[str, slice]:
    """Where each key's dims sit in stack_state's output: key -> slice, for keys of sizes[key] dims each."""
    bounds = np.cumsum([0] + [sizes[k] for k in keys]).tolist()
    return {k: slice(a, b) for k, a, b in zip(keys, bounds[:-1], bounds[1:])}


def chunk_windows(states: Sequence[np.ndarray], actions: Sequence[np.ndarray], chunk: int,
                  stride: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Windows of episodes' states (T or T+1, S) and actions (T, A), one every `stride` steps: start (N, S),
    actions (N, Ta, A), frames (N, Ta, S); N is 0 when no episode holds a whole window.

    states[t] is observed before actions[t]; frames are states t+1..t+chunk.
    """
    starts, acts, frames = [], [], []
    for s, a in zip(states, actions):
        n = min(len(a), len(s) - 1) - chunk + 1  # windows whose frames are all recorded
        if n <= 0:
            continue
        idx = np.arange(0, n, stride)[:, None] + np.arange(chunk)[None]  # (n', Ta)
        starts.append(s[idx[:, 0]])
        acts.append(a[idx])
        frames.append(s[idx + 1])
    if not starts:
        s_dim, a_dim = (np.shape(states[0])[-1], np.shape(actions[0])[-1]) if len(states) else (0, 0)
        return torch.zeros(0, s_dim), torch.zeros(0, chunk, a_dim), torch.zeros(0, chunk, s_dim)
    return tuple(torch.as_tensor(np.concatenate(x)).float() for x in (starts, acts, frames))  # type: ignore


def train_chunk_dynamics(states: Sequence[np.ndarray], actions: Sequence[np.ndarray], chunk: int, *, steps: int,
                         batch: int = 1024, lr: float = 1e-3, hidden: int = 512, layers: int = 3, seed: int = 0,
                         periods: Sequence[float] = (), position: int = 0, on_step: Any = None,
                         device: torch.device | str = "cpu") -> ChunkDynamics:
    """Fit ChunkDynamics on episodes (Adam, cosine LR to lr/100) on `device`; `on_step(step, loss)` after every step.

    The normalisers are fit on the CPU and the batches drawn by a CPU generator, so every device sees the same
    batches. A NaN/Inf loss or final weight is a NonFiniteError.
    """
    torch.manual_seed(seed)
    start, acts, frames = chunk_windows(states, actions, chunk)
    model = ChunkDynamics(start.shape[1], chunk, acts.shape[2], hidden=hidden, layers=layers, periods=periods,
                          position=position)
    model.fit_normalisers(start, acts, frames)
    device = torch.device(device)
    model.to(device)
    start, acts, frames = start.to(device), acts.to(device), frames.to(device)  # the windows move once
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps, eta_min=lr / 100)
    generator = torch.Generator().manual_seed(seed)
    for step in range(steps):
        idx = torch.randint(0, len(start), (batch,), generator=generator).to(device)
        loss = model.loss(start[idx], acts[idx], frames[idx])
        value = float(loss.detach())
        check_finite_loss(f"dynamics (seed {seed})", step + 1, {"mse": value}, "lower dynamics.lr?")
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if on_step is not None:
            on_step(step + 1, value)
    check_finite_params(f"dynamics (seed {seed})", model, "lower dynamics.lr?")
    return model.eval()


@torch.no_grad()
def forecast_errors(model: ChunkDynamics | DynamicsEnsemble, states: Sequence[np.ndarray],
                    actions: Sequence[np.ndarray], key_slices: Mapping[str, slice], std: np.ndarray,
                    chunks: int) -> dict[str, dict[str, list[float]]]:
    """Held-out episodes: per key, MSE (per-dim std units) of chained chunk forecasts and of copy-last, 1..chunks ahead.

    Every window of chunks * model.chunk actions is predicted chunk by chunk from its first real state (on the
    model's device; the errors are computed on the CPU).
    """
    horizon = chunks * model.chunk
    starts, acts, frames = chunk_windows(states, actions, horizon)  # (N, S), (N, H, A), (N, H, S)
    if len(starts) == 0:
        raise ValueError(f"no held-out episode is longer than {horizon} steps")
    scale = torch.as_tensor(std, dtype=torch.float32)
    after_chunk = slice(model.chunk - 1, None, model.chunk)  # the state after each chunk
    real = frames[:, after_chunk]  # (N, chunks, S)
    device = next(model.parameters()).device
    guess = {"model_error": model.rollout(starts.to(device), acts.to(device))[:, after_chunk].cpu(),
             "copy_last_error": starts[:, None].expand_as(real)}
    return {key: {name: (((g[..., sl] - real[..., sl]) / scale[sl]) ** 2).mean((0, 2)).tolist()
                  for name, g in guess.items()} for key, sl in key_slices.items()}


def dynamics_checkpoint(model: ChunkDynamics | DynamicsEnsemble, keys: Sequence[str]) -> dict:
    """What torch.save writes: the architecture, the state keys, and the weights on the CPU (each member's, for an
    ensemble)."""
    if isinstance(model, DynamicsEnsemble):
        return {"keys": list(keys), "members": [dynamics_checkpoint(m, keys) for m in model.members]}
    return {"state_dim": model.state_dim, "chunk": model.chunk, "action_dim": model.action_dim,
            "hidden": model.hidden, "layers": model.layers, "periods": model.periods, "position": model.position,
            "keys": list(keys), "state_dict": cpu_state_dict(model)}


def load_dynamics(path: str, device: torch.device | str = "cpu",
                  made_by: str | None = None) -> tuple[ChunkDynamics | DynamicsEnsemble, list[str]]:
    """A saved ChunkDynamics or DynamicsEnsemble (eval mode, on `device`) and the obs keys its state is made of;
    a damaged or non-finite file is a CheckpointError naming it and `made_by`, the stage that writes it."""
    ckpt = read_checkpoint(path, made_by=made_by, map_location=device)
    with rebuilding(path, "dynamics", made_by):
        if "members" in ckpt:
            model: ChunkDynamics | DynamicsEnsemble = DynamicsEnsemble([_from_checkpoint(c) for c in ckpt["members"]])
        else:
            model = _from_checkpoint(ckpt)
        keys = list(ckpt["keys"])
    check_finite_checkpoint(path, model, made_by)
    return model.to(device).eval(), keys


def _from_checkpoint(ckpt: dict) -> ChunkDynamics:
    model = ChunkDynamics(ckpt["state_dim"], ckpt["chunk"], ckpt["action_dim"], ckpt["hidden"], ckpt["layers"],
                          ckpt.get("periods", ()), ckpt.get("position", 0))
    model.load_state_dict(ckpt["state_dict"])
    return model

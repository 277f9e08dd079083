"""Closed-loop rollouts of a policy in the real env, with the world model's posterior as its eyes.

The policy never sees raw observations: each real frame and the action executed before it are
filtered by the frozen world model into features concat(h, z), exactly as the demos were encoded.
The policy samples an action chunk from the last `obs_horizon` features, `execute` actions of it
run, and it replans. Several envs step in lockstep so that filtering and sampling run batched.
A plain list of envs is used rather than gymnasium's SyncVectorEnv: its auto-reset would start a
new episode from an unseeded state, and every episode here must start from its fixed seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from diwa.config import EvaluateConfig
from diwa.evaluation.stats import success_summary
from diwa.evaluation.video import side_by_side
from diwa.world_model.featurizer import Featurizer

ActFn = Callable[[np.ndarray], np.ndarray]  # features (B, To, D) -> action chunk (B, Ta, A)
Cameras = str | Sequence[str]  # one camera, or several rendered side by side


def render_views(env: Any, camera: Cameras) -> np.ndarray:
    """The env's current frame from one camera (H, W, 3), or from several left to right (H, n*W, 3)."""
    if isinstance(camera, str):
        return env.unwrapped.render_camera(camera)
    return side_by_side([env.unwrapped.render_camera(c) for c in camera])


def numpy_act(act_batch: Callable[[torch.Tensor], torch.Tensor], device: Any) -> ActFn:
    """A torch chunk function (condition (B, To, D) -> chunk (B, Ta, A)) as the numpy ActFn rollouts call."""
    return lambda cond: act_batch(torch.as_tensor(cond, dtype=torch.float32, device=device)).cpu().numpy()


@dataclass
class EvalResult:
    """Per-episode outcome of an evaluation, in start-seed order."""

    seeds: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # rendered episodes, each (T, H, n*W, 3) uint8, n cameras
    actions: list[np.ndarray] = field(default_factory=list, compare=False)  # each episode's executed actions (L, A)
    features: list[np.ndarray] = field(default_factory=list, compare=False)  # each episode's filtered frames (L+1, D)
    observations: list[dict[str, np.ndarray]] = field(default_factory=list, compare=False)  # each episode's (L+1, d)

    @property
    def start_features(self) -> list[np.ndarray]:
        """Each episode's filtered first frame (D,)."""
        return [f[0] for f in self.features]

    @property
    def start_obs(self) -> list[dict[str, np.ndarray]]:
        """Each episode's reset observation, key -> (d,)."""
        return [{k: v[0] for k, v in o.items()} for o in self.observations]

    def summary(self) -> dict[str, float | int]:
        """Success rate with its 95% Wilson interval and episode lengths."""
        return success_summary(self.successes, self.lengths)


def _stack_obs(obs: list[dict[str, np.ndarray]], keys: Sequence[str]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs]) for k in keys}


def _run_batch(envs: Sequence[Any], act: ActFn, featurizer: Featurizer, seeds: Sequence[int], *, skill: str,
               max_steps: int, execute: int, obs_horizon: int, render: Sequence[bool],
               camera: Cameras, extra_keys: Sequence[str] = ()) -> tuple[
                   list[bool], list[int], list[np.ndarray], list[np.ndarray], list[np.ndarray],
                   list[dict[str, np.ndarray]]]:
    """Run len(seeds) episodes at once, one per env; returns successes, lengths, rendered frames, the actions
    each episode executed, its filtered features (start frame first) and its observations (start frame first,
    each key (L+1, d), the world model's keys and `extra_keys`)."""
    envs = envs[:len(seeds)]
    obs = [env.reset(seed=int(s), options={"skill": skill})[0] for env, s in zip(envs, seeds)]
    return replan_episodes(envs, obs, act, featurizer, max_steps=max_steps, execute=execute, obs_horizon=obs_horizon,
                           render=render, camera=camera, extra_keys=extra_keys)


def replan_episodes(envs: Sequence[Any], obs: list[dict[str, np.ndarray]], act: ActFn, featurizer: Featurizer, *,
                    max_steps: int, execute: int, obs_horizon: int, render: Sequence[bool] | None = None,
                    camera: Cameras = (), extra_keys: Sequence[str] = ()) -> tuple[
                        list[bool], list[int], list[np.ndarray], list[np.ndarray], list[np.ndarray],
                        list[dict[str, np.ndarray]]]:
    """The replanning loop from each env's reset observation `obs` (one per env): a fresh filter from that frame,
    a chunk from the last obs_horizon features, `execute` actions of it, until success or max_steps. Returns
    _run_batch's tuple (successes, lengths, rendered frames, executed actions, filtered features, observations:
    the world model's keys and the env's `extra_keys`)."""
    n = len(envs)
    render = [False] * n if render is None else render
    keys = list(featurizer.model.obs_shapes)
    recorded = keys + [k for k in extra_keys if k not in keys]
    obs = list(obs)
    seen: list[list[dict[str, np.ndarray]]] = [[{k: np.array(o[k]) for k in recorded}] for o in obs]  # per episode
    action_dim = envs[0].action_space.shape[0]
    state = featurizer.initial(n)
    state, feats = featurizer.step(state, _stack_obs(obs, keys), np.zeros((n, action_dim), np.float32),
                                   np.ones(n, dtype=bool))
    filtered: list[list[np.ndarray]] = [[f] for f in feats.copy()]  # per episode, (D,) per frame
    history = [feats] * obs_horizon  # the start is padded by repeating the first frame, as in training
    done = np.zeros(n, dtype=bool)
    success = np.zeros(n, dtype=bool)
    lengths = np.full(n, max_steps)
    frames: list[list[np.ndarray]] = [[render_views(env, camera)] if r else []
                                      for env, r in zip(envs, render)]
    executed: list[list[np.ndarray]] = [[] for _ in range(n)]
    steps = 0
    while steps < max_steps and not done.all():
        chunk = act(np.stack(history[-obs_horizon:], 1))  # (n, Ta, A)
        for j in range(min(execute, chunk.shape[1])):
            if steps >= max_steps or done.all():
                break
            actions = np.asarray(chunk[:, j], dtype=np.float32)  # (n, A)
            stepped = ~done  # finished envs are not stepped again
            for i, env in enumerate(envs):
                if done[i]:
                    continue  # finished envs keep their last observation; their features are ignored
                obs[i], _, _, _, info = env.step(actions[i])
                executed[i].append(actions[i])
                if render[i]:
                    frames[i].append(render_views(env, camera))
                if info.get("success", False):
                    done[i], success[i], lengths[i] = True, True, steps + 1
            steps += 1
            state, feats = featurizer.step(state, _stack_obs(obs, keys), actions, np.zeros(n, dtype=bool))
            history.append(feats)
            for i in np.flatnonzero(stepped):
                filtered[i].append(feats[i])
                seen[i].append({k: np.array(obs[i][k]) for k in recorded})
    observations = [{k: np.stack([o[k] for o in episode]) for k in recorded} for episode in seen]
    return (success.tolist(), lengths.tolist(), [np.stack(f) for f in frames if f],
            [np.stack(a) for a in executed], [np.stack(f) for f in filtered], observations)


def evaluate_policy(envs: Sequence[Any], act: ActFn, featurizer: Featurizer, *, skill: str,
                    start_seeds: Sequence[int], max_steps: int, execute: int, obs_horizon: int = 1,
                    render_episodes: int = 0, camera: Cameras = (), extra_keys: Sequence[str] = (),
                    on_batch: Callable[[int], None] | None = None) -> EvalResult:
    """Roll `act` out from every seeded start (skill precondition met), len(envs) episodes at a time; the first
    `render_episodes` are rendered from `camera` (several cameras: side by side in each frame), one the env spec
    declares (EnvSpec.cameras). Observations keep the world model's keys and the env's `extra_keys`."""
    if not envs:
        raise ValueError("evaluate_policy needs at least one env")
    if render_episodes > 0 and not camera:
        raise ValueError("evaluate_policy: render_episodes > 0 needs a camera (one of the env spec's cameras)")
    result = EvalResult()
    for lo in range(0, len(start_seeds), len(envs)):
        seeds = list(start_seeds[lo: lo + len(envs)])
        render = [lo + i < render_episodes for i in range(len(seeds))]
        successes, lengths, frames, executed, filtered, observations = _run_batch(
            envs, act, featurizer, seeds, skill=skill, max_steps=max_steps, execute=execute, obs_horizon=obs_horizon,
            render=render, camera=camera, extra_keys=extra_keys)
        result.seeds += seeds
        result.successes += successes
        result.lengths += lengths
        result.frames += frames
        result.actions += executed
        result.features += filtered
        result.observations += observations
        if on_batch is not None:
            on_batch(len(seeds))
    return result


def evaluate_from_starts(envs: Sequence[Any], policy: Any, featurizer: Featurizer, *, skill: str, cfg: EvaluateConfig,
                         seed: int, **kwargs: Any) -> EvalResult:
    """`evaluate_policy` of a loaded policy from cfg's starts (start_seed + i) with torch seeded by `seed`: every
    policy compared draws the same sampling noise. kwargs go to evaluate_policy (render_episodes, on_batch)."""
    torch.manual_seed(seed)
    return evaluate_policy(envs, policy.act, featurizer, skill=skill,
                           start_seeds=[cfg.start_seed + i for i in range(cfg.episodes)], max_steps=cfg.max_steps,
                           execute=policy.cfg.execute, obs_horizon=policy.cfg.obs_horizon, **kwargs)


def rollout_strip(frames: np.ndarray, columns: int = 8) -> np.ndarray:
    """`columns` evenly spaced frames of one episode (T, H, W, 3) side by side → (H, columns*W, 3)."""
    picks = np.linspace(0, len(frames) - 1, num=min(columns, len(frames))).round().astype(int)
    return np.concatenate([frames[i] for i in picks], 1)

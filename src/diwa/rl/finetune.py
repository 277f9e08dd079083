"""The fine-tuning loop: roll the policy out in imagined envs, estimate advantages, update with DPPO."""
from __future__ import annotations

import time
from typing import Callable

import torch

from diwa.config import FinetuneConfig
from diwa.guards import check_finite_params
from diwa.imagination.base import ImaginedEnv
from diwa.rl.advantages import RunningRewardScaler, gae
from diwa.rl.ppo import NAME, DiffusionPPO


def collect_rollout(ppo: DiffusionPPO, env: ImaginedEnv, obs: torch.Tensor, steps: int, execute: int,
                    generator: torch.Generator | None = None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """`steps` chunk decisions in every env; returns the rollout (S, B, ...) and the next condition."""
    keys = ("cond", "chain", "log_probs", "values", "next_values", "rewards", "success_prob", "terminated",
            "truncated")
    buf: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for _ in range(steps):
        decision = ppo.sample(obs, generator)
        out = env.step(decision.actions[:, :execute])
        buf["cond"].append(obs)
        buf["chain"].append(decision.chain)
        buf["log_probs"].append(decision.log_probs)
        buf["values"].append(ppo.value(obs))
        buf["next_values"].append(ppo.value(out.final_obs))
        buf["rewards"].append(out.reward)
        buf["success_prob"].append(out.success_prob)
        buf["terminated"].append(out.terminated)
        buf["truncated"].append(out.truncated)
        obs = out.obs
    return {k: torch.stack(v) for k, v in buf.items()}, obs


def finetune(ppo: DiffusionPPO, env: ImaginedEnv, cfg: FinetuneConfig, *, execute: int, seed: int,
             on_iteration: Callable[[int, dict[str, float]], None] | None = None) -> list[dict[str, float]]:
    """`cfg.iterations` PPO iterations in imagination (the first `critic_warmup_iters` train the critic only);
    a NaN/Inf loss or final policy weight is a NonFiniteError."""
    generator = torch.Generator(device="cpu").manual_seed(seed)
    scaler = RunningRewardScaler(env.num_envs, cfg.gamma) if cfg.reward_scaling else None
    obs = env.reset()
    history = []
    for iteration in range(1, cfg.iterations + 1):
        start = time.perf_counter()
        ppo.policy.eval()
        roll, obs = collect_rollout(ppo, env, obs, cfg.steps_per_iter, execute, generator)
        ends = roll["terminated"] | roll["truncated"]
        rewards = roll["rewards"]
        if scaler is not None:
            rewards = torch.stack([scaler(r, e) for r, e in zip(rewards, ends)])
        advantages, returns = gae(rewards, roll["values"], roll["next_values"], roll["terminated"], ends,
                                  cfg.gamma, cfg.gae_lambda)
        rollout_seconds = time.perf_counter() - start
        ppo.policy.train()
        flat = {k: v.flatten(0, 1) for k, v in roll.items()}
        actor = iteration > cfg.critic_warmup_iters
        stats = ppo.update(flat["cond"], flat["chain"], flat["log_probs"], advantages.flatten(), returns.flatten(),
                           actor=actor, generator=generator)
        episodes = int(ends.sum())
        successes = int((roll["rewards"] > 0).sum())  # an episode halted as a failure ends unpaid
        row = {"iteration": iteration, "episodes": episodes,
               "imagined_success_rate": successes / episodes if episodes else float("nan"),
               "imagined_return": float(roll["rewards"].sum() / max(episodes, 1)),
               "success_prob_mean": float(roll["success_prob"].mean()),
               "actor_updated": float(actor), "rollout_seconds": rollout_seconds,
               "seconds": time.perf_counter() - start, **stats}
        history.append(row)
        if on_iteration is not None:
            on_iteration(iteration, row)
    check_finite_params(NAME, ppo.policy, "lower finetune.actor_lr?")
    return history

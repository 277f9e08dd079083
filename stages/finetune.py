"""Stage finetune: PPO over the denoising chain inside the world model → data/policy/<skill>/seed<N>/finetuned.pt.

No simulator is built or stepped: episodes start from every demo's first frame, chunks run in the
imagination the `imagination` params ask for (by default the state dynamics MLP, its frames filtered by
the RSSM's posterior; `dynamics: rssm` is the world model's prior, as in the paper), and the reward is
the latent success classifier at each chunk's end (`reward: decoded_oracle` is a privileged ablation).
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.imagination import demo_starts
from diwa.policy import load_policy, policy_checkpoint
from diwa.rl.finetune import finetune
from diwa.rl.ppo import DiffusionPPO
from diwa.tracking import stage_run
from diwa.world_model.train import load_world_model
from stages.common import (parse_args, progress, repo_root, run_main, save_figure, save_torch, seeded_params,
                           skill_argument, skill_imagination, skill_spec, write_json)

LOGGED = ("imagined_success_rate", "imagined_return", "success_prob_mean", "approx_kl", "clip_fraction",
          "value_loss", "policy_loss", "bc_loss", "std", "ratio", "epochs", "seconds", "episodes")


def _curve_plot(history: list[dict], skill: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    its = [h["iteration"] for h in history]
    ax.plot(its, [h["imagined_success_rate"] for h in history], "o-", label="imagined success rate")
    ax.plot(its, [h["success_prob_mean"] for h in history], "s--", label="mean classifier P(success)")
    ax.set_xlabel("PPO iteration")
    ax.set_ylim(0, 1)
    ax.set_title(f"fine-tuning in imagination: {skill}")
    ax.legend()
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to fine-tune", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["env", "imagination", "finetune", "tracking"],
                                             args.overrides), args.seed)
    cfg, root, skill = params.finetune, repo_root(), args.skill
    key = paths.run_key(skill, params.seed)
    spec = skill_spec(params.env.name, skill)
    device = resolve_device(params.device, params.matmul_precision)
    torch.manual_seed(params.seed)
    world_model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    world_model.requires_grad_(False)
    policy = load_policy(str(root / paths.policy(skill, params.seed, "base")), device, made_by="pretrain_policy")
    imagination = skill_imagination(params.imagination, world_model, spec, skill, policy, root)
    feats, states = demo_starts(root / paths.latents(skill), root / paths.demos(skill), imagination.state_keys,
                                skill=skill)
    env = imagination.env(torch.from_numpy(feats).to(device),
                          None if states is None else torch.from_numpy(states).to(device),
                          num_envs=cfg.envs, max_episode_steps=cfg.max_episode_steps,
                          obs_horizon=policy.cfg.obs_horizon, generator=torch.Generator().manual_seed(params.seed))
    start_counts = {"demo_starts": len(feats)}
    ppo = DiffusionPPO(policy, cfg, device)
    section = {"seed": params.seed, "device": params.device, "imagination": params.imagination.model_dump(),
               "finetune": cfg.model_dump(), **start_counts}
    with stage_run("finetune", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["imagination", "finetune"])) as run, progress() as bar:
        task = bar.add_task(f"finetune {skill}", total=cfg.iterations)
        start = time.perf_counter()

        def on_iteration(iteration: int, row: dict[str, float]) -> None:
            bar.advance(task)
            run.log_metrics({k: row[k] for k in LOGGED if k in row and np.isfinite(row[k])}, step=iteration)
            run.log_metrics({"wall_seconds": time.perf_counter() - start}, step=iteration)

        history = finetune(ppo, env, cfg, execute=policy.cfg.execute, seed=params.seed, on_iteration=on_iteration)
        tuned = ppo.policy.eval()
        save_torch(policy_checkpoint(tuned, tuned.cfg, tuned.cond_dim, tuned.action_dim),
                   root / paths.policy(skill, params.seed, "finetuned"))
        first, last = history[0], history[-1]
        metrics = {"iterations": cfg.iterations, "env_steps": 0,
                   "imagined_success_rate": {"first": first["imagined_success_rate"],
                                             "last": last["imagined_success_rate"]},
                   "success_prob_mean": {"first": first["success_prob_mean"], "last": last["success_prob_mean"]},
                   "approx_kl_last": last["approx_kl"], "seconds": time.perf_counter() - start, **start_counts,
                   "history": [{k: v for k, v in h.items()} for h in history]}
        write_json(root / paths.metrics("finetune", key), metrics)
        run.log_metrics({"env_steps": 0, "seconds": metrics["seconds"]})
        plot = root / paths.plot(f"finetune/{key}")
        save_figure(_curve_plot(history, skill), plot)
        run.log_artifact(plot)


if __name__ == "__main__":
    run_main(main)

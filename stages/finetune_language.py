"""Stage finetune_language: the plan-free language policy fine-tuned by PPO in imagination → data/language/finetuned.pt.

One PPO run over every skill at once: `language.finetune_envs` imagined envs spread evenly over the
skills, each skill's envs starting from its demos' first frames with its own latent classifier as
the reward (the `imagination` and `finetune` params, as the per-skill stage), and each env
following one training phrasing of its skill (its projected embedding appended to the features, as
in training; env i of a skill takes phrasing i mod n). The planner is not fine-tuned: its chain
denoises plans of states and actions, and only the plan-free policy's chain is a policy over actions.
No simulator is built or stepped.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.errors import DataError
from diwa.imagination import demo_starts
from diwa.language.envs import InstructedEnvs
from diwa.policy import policy_checkpoint
from diwa.rl.finetune import finetune
from diwa.rl.ppo import DiffusionPPO
from diwa.tracking import stage_run
from diwa.world_model.train import load_world_model
from stages.common import (parse_args, progress, repo_root, run_main, save_figure, save_torch, skill_imagination,
                           skill_spec, write_json)
from stages.evaluate_language import load_instruction_policy
from stages.finetune import LOGGED, _curve_plot
from stages.train_planner import load_instructions


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "demos", "imagination", "finetune", "language", "tracking"],
                               args.overrides)
    cfg, root, lang = params.finetune, repo_root(), params.language
    device = resolve_device(params.device, params.matmul_precision)
    torch.manual_seed(params.seed)
    policy, project, skills = load_instruction_policy(root, paths.LANGUAGE_POLICY, device, "train_language_policy")
    if lang.finetune_envs < len(skills):
        raise DataError(f"language.finetune_envs ({lang.finetune_envs}) must give every one of the "
                        f"{len(skills)} skills at least one env")
    world_model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    world_model.requires_grad_(False)
    table = load_instructions(root, skills, "train")
    per_skill = lang.finetune_envs // len(skills)
    envs, embeddings = [], []
    for i, skill in enumerate(skills):
        imagination = skill_imagination(params.imagination, world_model, skill_spec(params.env.name, skill), skill,
                                        policy, root)
        feats, states = demo_starts(root / paths.latents(skill), root / paths.demos(skill), imagination.state_keys,
                                    skill=skill)
        envs.append(imagination.env(torch.from_numpy(feats).to(device),
                                    None if states is None else torch.from_numpy(states).to(device),
                                    num_envs=per_skill, max_episode_steps=cfg.max_episode_steps,
                                    obs_horizon=policy.cfg.obs_horizon,
                                    generator=torch.Generator().manual_seed(params.seed * 1000 + i)))
        rows = [table.rows[i][j % len(table.rows[i])] for j in range(per_skill)]
        embeddings.append(torch.from_numpy(project(table.pooled[rows])))  # (n, S-1)
    env = InstructedEnvs(envs, embeddings)
    ppo = DiffusionPPO(policy, cfg, device)
    section = {"seed": params.seed, "device": params.device, "imagination": params.imagination.model_dump(),
               "finetune": cfg.model_dump(), "finetune_envs": lang.finetune_envs, "skills": skills}
    with stage_run("finetune_language", repo_root=root, cfg=params.tracking, params=section, seed=params.seed,
                   params_hash=params_hash(params, ["imagination", "finetune", "language"])) as run, \
            progress() as bar:
        task = bar.add_task("finetune language policy", total=cfg.iterations)
        start = time.perf_counter()

        def on_iteration(iteration: int, row: dict[str, float]) -> None:
            bar.advance(task)
            run.log_metrics({k: row[k] for k in LOGGED if k in row and np.isfinite(row[k])}, step=iteration)

        history = finetune(ppo, env, cfg, execute=policy.cfg.execute, seed=params.seed, on_iteration=on_iteration)
        tuned = ppo.policy.eval()
        out = policy_checkpoint(tuned, tuned.cfg, tuned.cond_dim, tuned.action_dim)
        out["skills"], out["instruction_projection"] = skills, project.state()
        save_torch(out, root / paths.LANGUAGE_FINETUNED)
        first, last = history[0], history[-1]
        metrics = {"iterations": cfg.iterations, "env_steps": 0, "envs_per_skill": per_skill, "skills": len(skills),
                   "imagined_success_rate": {"first": first["imagined_success_rate"],
                                             "last": last["imagined_success_rate"]},
                   "success_prob_mean": {"first": first["success_prob_mean"], "last": last["success_prob_mean"]},
                   "seconds": time.perf_counter() - start, "history": history}
        write_json(root / paths.metrics("language/finetune"), metrics)
        run.log_metrics({"env_steps": 0, "seconds": metrics["seconds"]})
        plot = root / paths.plot("language/finetune")
        save_figure(_curve_plot(history, "all skills, from instructions"), plot)
        run.log_artifact(plot)


if __name__ == "__main__":
    run_main(main)

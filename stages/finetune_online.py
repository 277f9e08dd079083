"""Stage finetune_online: the DPPO baseline, the same PPO in the real PlayTable with the oracle's reward.

For the skills in online.skills ([] skips it). It starts from the same base policy, counts every
simulator step, and reports how many it needed before its training-episode success rate reached
the success of the offline fine-tuned policy of the same seed in evaluation (data/metrics/eval/<skill>/seed<N>.json).
One iteration's training episodes are few (about ten), so "reached" means the success rate pooled
over the training episodes of the last MATCH_WINDOW iterations, all after the critic warm-up.
Its final policy is then evaluated as `evaluate` evaluates (the same starts, sampling seed and
step limit): with a budget as large as the offline one (online.envs = finetune.envs, online.iterations =
finetune.iterations) that is the same PPO with a perfect world model and reward.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import EnvConfig, load_stage_params, params_hash, resolve_device
from diwa.errors import DataError
from diwa.evaluation import evaluate_from_starts
from diwa.policy import load_policy, policy_checkpoint
from diwa.policy.diffusion import DiffusionPolicy
from diwa.rl.finetune import finetune
from diwa.rl.online import RealEnvBatch
from diwa.rl.ppo import DiffusionPPO
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (make_env, parse_args, progress, read_metrics, repo_root, require_keys, run_main, save_torch,
                           seeded_params, skill_argument, skill_spec, write_json)

MATCH_WINDOW = 3  # iterations whose training episodes are pooled before comparing with the target


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to fine-tune online", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["env", "evaluate", "finetune", "online", "tracking"],
                                             args.overrides), args.seed)
    cfg, online, root, skill = params.finetune, params.online, repo_root(), args.skill
    key = paths.run_key(skill, params.seed)
    spec = skill_spec(params.env.name, skill)
    device = resolve_device(params.device, params.matmul_precision)
    torch.manual_seed(params.seed)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    policy = load_policy(str(root / paths.policy(skill, params.seed, "base")), device, made_by="pretrain_policy")
    rel, stage = paths.metrics("eval", key), f"evaluate@{skill}-{params.seed}"
    evaluation = read_metrics(root, rel, stage)
    if evaluation is None:
        raise DataError(f"{rel}: no evaluation to match (run stage {stage})")
    target = require_keys(evaluation, ["finetuned.success_rate"], rel, stage)["finetuned"]["success_rate"]
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
    envs = [make_env(spec, env_cfg, skill=skill) for _ in range(online.envs)]
    env = RealEnvBatch(envs, featurizer, skill=skill, max_episode_steps=cfg.max_episode_steps,
                       obs_horizon=policy.cfg.obs_horizon, seed=params.seed + 7919)  # not the evaluation starts
    run_cfg = cfg.model_copy(update={"iterations": online.iterations, "envs": online.envs})
    ppo = DiffusionPPO(policy, run_cfg, device)
    curve: list[dict[str, float]] = []
    section = {"seed": params.seed, "device": params.device, "finetune": cfg.model_dump(), "online": online.model_dump(),
               "target": target}
    with stage_run("finetune_online", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["finetune", "online"])) as run, progress() as bar:
        task = bar.add_task(f"online DPPO {skill}", total=run_cfg.iterations)
        start = time.perf_counter()

        def on_iteration(iteration: int, row: dict[str, float]) -> None:
            bar.advance(task)
            episodes = int(row["episodes"])
            successes = round(row["imagined_success_rate"] * episodes) if episodes else 0
            point = {"iteration": iteration, "env_steps": env.env_steps, "episodes": episodes,
                     "successes": successes, "success_rate": successes / episodes if episodes else float("nan")}
            window = [*curve[-(MATCH_WINDOW - 1):], point]  # training episodes of the last MATCH_WINDOW iterations
            n = sum(p["episodes"] for p in window)
            point["window_success_rate"] = sum(p["successes"] for p in window) / n if n else float("nan")
            curve.append(point)
            run.log_metrics({"success_rate": point["success_rate"], "window_success_rate": point["window_success_rate"],
                             "env_steps": env.env_steps, "approx_kl": row["approx_kl"],
                             "value_loss": row["value_loss"]}, step=env.env_steps)

        finetune(ppo, env, run_cfg, execute=policy.cfg.execute, seed=params.seed, on_iteration=on_iteration)
        reached = [p["env_steps"] for p in curve if p["iteration"] >= cfg.critic_warmup_iters + MATCH_WINDOW
                   and np.isfinite(p["window_success_rate"]) and p["window_success_rate"] >= target]
        metrics = {"env_steps": env.env_steps, "target_success_rate": target,
                   "steps_to_match": reached[0] if reached else None, "curve": curve,
                   "seconds": time.perf_counter() - start}
        tuned = ppo.policy.eval()
        metrics["evaluation"] = _evaluate(tuned, spec, env_cfg, featurizer, params, skill, bar)
        save_torch(policy_checkpoint(tuned, tuned.cfg, tuned.cond_dim, tuned.action_dim),
                   root / paths.policy(skill, params.seed, "online"))
        write_json(root / paths.online_metrics(skill, params.seed), metrics)
        run.log_metrics({"env_steps_total": env.env_steps, "steps_to_match": metrics["steps_to_match"] or -1,
                         "eval_success_rate": metrics["evaluation"]["success_rate"]})


def _evaluate(policy: DiffusionPolicy, spec: Any, env_cfg: EnvConfig, featurizer: Featurizer, params: Any,
              skill: str, bar: Any) -> dict[str, Any]:
    """The policy in the real simulator from the evaluation starts, as the evaluate stage runs it."""
    cfg = params.evaluate
    envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(cfg.num_envs, cfg.episodes))]
    task = bar.add_task(f"evaluate {skill} online", total=cfg.episodes)
    result = evaluate_from_starts(envs, policy, featurizer, skill=skill, cfg=cfg, seed=params.seed,
                                  on_batch=lambda n: bar.advance(task, n))
    return {**result.summary(), "start_seeds": [result.seeds[0], result.seeds[-1]],
            "per_episode_success": [bool(s) for s in result.successes]}


if __name__ == "__main__":
    run_main(main)

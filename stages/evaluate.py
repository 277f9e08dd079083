"""Stage evaluate: one skill's base and fine-tuned policies in the real simulator → data/metrics/eval/<skill>/seed<N>.json.

Every policy starts from the same seeded start states (episode i resets with seed
evaluate.start_seed + i, the skill's precondition met), sees the world model's filtered features
of the real observations, samples a chunk, executes `policy.execute` actions and replans. Success
is the oracle's; rates come with 95% Wilson intervals.

With evaluate.imagined_repeats > 0 each policy is also run in fine-tuning's imagination (finetune.dynamics:
the world model's prior, or the state dynamics MLP filtered by the world model; rewarded as fine-tuning
is: the skill's classifier, or finetune.reward's oracle) from the first frame of every real episode:
the imagined success rate beside the real one, and whether imagination succeeds on the starts that
succeed for real, measure how far the fine-tuning signal can be trusted. `replay`
separates the world model from the policy's sampling noise: each real episode's executed actions are
replayed open loop in imagination from its start, so P(imagined success | real success) against
P(imagined success | real failure) says whether the reward in imagination tells the two apart for
the very same actions. `filtered` takes the world model's dynamics out too: fine-tuning's success rule
on the real episode's own filtered frames, so P(fires | real failure) is the reward's false-alarm rate
on the policy's real states. With evaluate.sensitivity_noise, the base policy with Gaussian noise on every
action is evaluated both ways too: how much of its real success drop imagination sees. With
evaluate.branch_episodes, the first real base episodes are branched at every decision (the policy's
chunk against the same chunk plus noise, for real from the restored simulator state and in the RSSM's
imagination from the filtered features): whether imagination's branches diverge where the real ones
do, and whether a real outcome flip flips the imagined reward.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.evaluation import evaluate_from_starts, evaluate_policy, imagination_calibration
from diwa.evaluation.branching import branch_episodes, branch_summary, supports_branching
from diwa.evaluation.rollout import rollout_strip
from diwa.evaluation.sensitivity import sensitivity_summary, with_action_noise
from diwa.policy import load_policy
from diwa.dynamics import stack_state
from diwa.rl.dream import filtered_successes, imagined_successes, replayed_successes
from diwa.rl.state_dream import state_imagined_successes
from diwa.compare import register_policy
from diwa.tracking import git_commit, stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (WORLD_MODEL, make_env, parse_args, progress, repo_root, reward_function, run_key,
                           run_main, seeded_params, skill_argument, skill_spec, state_dream_kwargs, write_json)

POLICIES = ("base", "finetuned")



def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to evaluate", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["env", "evaluate", "finetune", "tracking"],
                                             args.overrides), args.seed)
    cfg, root, skill = params.evaluate, repo_root(), args.skill
    key = run_key(skill, params.seed)
    if cfg.render_episodes > 0:  # before MuJoCo is imported (it reads MUJOCO_GL once)
        from diwa.envs.rendering import select_backend

        select_backend(params.env.render_backend)
    spec = skill_spec(params.env.name, skill)
    device = resolve_device(params.device)
    model, _ = load_world_model(str(root / WORLD_MODEL), device)
    featurizer = Featurizer(model, device)
    obs_keys = list(model.obs_shapes)
    env_cfg = params.env.model_copy(update={"obs_keys": obs_keys})
    envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(cfg.num_envs, cfg.episodes))]
    seeds = [cfg.start_seed + i for i in range(cfg.episodes)]
    present = [name for name in POLICIES if (root / f"data/policy/{key}/{name}.pt").exists()]
    if "base" not in present:
        raise FileNotFoundError(f"data/policy/{key}/base.pt: no base policy to evaluate (run pretrain_policy)")
    reward_fn = reward_function(params.finetune, skill, spec, model, device) if cfg.imagined_repeats > 0 else None
    section = {"seed": params.seed, "device": params.device, "evaluate": cfg.model_dump(), "policies": present}
    metrics: dict = {"start_seeds": [seeds[0], seeds[-1]], "imagination_dynamics": params.finetune.dynamics}
    with stage_run("evaluate", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["env", "evaluate"])) as run, progress() as bar:
        loaded, imagination = {}, {}
        for name in present:
            policy = loaded[name] = load_policy(str(root / f"data/policy/{key}/{name}.pt"), device)
            task = bar.add_task(f"evaluate {skill} {name}", total=cfg.episodes)
            start = time.perf_counter()
            result = evaluate_from_starts(envs, policy, featurizer, skill=skill, cfg=cfg, seed=params.seed,
                                          render_episodes=cfg.render_episodes,
                                          on_batch=lambda n, t=task: bar.advance(t, n))
            summary = {**result.summary(), "seconds": time.perf_counter() - start,
                       "per_episode_success": [bool(s) for s in result.successes]}
            if reward_fn is not None:
                imagine = imagination[name] = imagination_fn(cfg, params, policy, model, reward_fn, skill, spec, device)
                torch.manual_seed(params.seed)
                imagined = imagine(policy.act_batch, result)
                summary["imagination"] = imagination_calibration(result.successes, imagined.cpu().numpy())
                torch.manual_seed(params.seed)
                replayed = imagine(None, result)
                summary["replay"] = imagination_calibration(result.successes, replayed.cpu().numpy())
                rule = _imagination_rule(cfg, params, policy)
                filtered = filtered_successes(reward_fn, [torch.from_numpy(f).to(device) for f in result.features],
                                              execute=policy.cfg.execute, success_threshold=rule["success_threshold"],
                                              success_frames=rule["success_frames"])
                summary["filtered"] = imagination_calibration(result.successes, filtered.cpu().numpy()[None])
                for block in ("imagination", "replay", "filtered"):
                    run.log_metrics({f"{name}/{block}/{k}": v for k, v in summary[block].items()
                                     if isinstance(v, float)})
            metrics[name] = summary
            run.log_metrics({f"{name}/{k}": v for k, v in summary.items() if isinstance(v, (int, float))})
            for i, frames in enumerate(result.frames):
                run.log_image(rollout_strip(frames), f"rollouts/{name}_{i}.png")
        if cfg.sensitivity_noise and reward_fn is not None:
            metrics["sensitivity"] = _sensitivity(cfg, params, skill, loaded["base"], envs, featurizer,
                                                  imagination["base"], seeds, metrics["base"], bar)
            for level in metrics["sensitivity"]:
                run.log_metrics({f"sensitivity/noise{level['noise']}/{k}": v for k, v in level.items()
                                 if isinstance(v, float)})
        if cfg.branch_episodes > 0 and reward_fn is not None and supports_branching(envs[0]):
            metrics["branching"] = _branching(cfg, params, skill, loaded["base"], envs[0], featurizer, reward_fn, seeds)
            run.log_metrics({f"branching/{k}/{m}": v for k, block in metrics["branching"]["by_key"].items()
                             for m, v in block.items() if isinstance(v, float)})
        if "base" in metrics and "finetuned" in metrics:
            metrics["difference"] = metrics["finetuned"]["success_rate"] - metrics["base"]["success_rate"]
            run.log_metrics({"difference": metrics["difference"]})
        for name in present:  # the evaluated state dicts, registered with their real-simulator success
            run.log_artifact(root / f"data/policy/{key}/{name}.pt", "policy")
        if "finetuned" in present and cfg.register_policy:
            version = register_policy(run.client, run_id=run.run_id, artifact_path="policy/finetuned.pt",
                                      name=f"diwa-{skill}", success_rate=metrics["finetuned"]["success_rate"],
                                      code_version=git_commit(root), tags={"diwa.skill": skill})
            metrics["registered"] = {"name": version.name, "version": version.version, "champion": version.champion}
            print(f"registered {version.name} v{version.version}" + (" (champion)" if version.champion else ""))
        write_json(root / f"data/metrics/eval/{key}.json", metrics)


def _imagination_rule(cfg, params, policy) -> dict:
    """Keyword settings of imagined and replayed episodes: the evaluation's length, fine-tuning's success rule."""
    return dict(repeats=cfg.imagined_repeats, max_episode_steps=cfg.max_steps, execute=policy.cfg.execute,
                success_threshold=params.finetune.success_threshold, sample_latents=params.finetune.sample_latents,
                success_frames=params.finetune.success_frames)


def imagination_fn(cfg, params, policy, model, reward_fn, skill: str, spec, device):
    """imagine(act, real result) -> imagined outcomes (repeats, N) from the real episodes' starts, in fine-tuning's
    imagination; act None replays each real episode's executed actions instead."""
    rule = _imagination_rule(cfg, params, policy)
    if params.finetune.dynamics == "state":
        kwargs = state_dream_kwargs(params.finetune, skill, spec, model, reward_fn, policy.cfg.execute, device)
        keys = list(kwargs["obs_keys"])

        def imagine_state(act, result) -> torch.Tensor:
            starts = torch.from_numpy(np.stack(result.start_features)).to(device)  # (N, D)
            states = torch.from_numpy(np.stack([stack_state(o, keys) for o in result.start_obs])).to(device)  # (N, S)
            replay = None if act is not None else [torch.from_numpy(a) for a in result.actions]
            return state_imagined_successes(kwargs, act, starts, states, repeats=rule["repeats"], replay=replay,
                                            max_episode_steps=rule["max_episode_steps"], execute=rule["execute"])

        return imagine_state

    def imagine_rssm(act, result) -> torch.Tensor:
        starts = torch.from_numpy(np.stack(result.start_features)).to(device)  # (N, D)
        if act is None:
            return replayed_successes(model, reward_fn, starts, [torch.from_numpy(a) for a in result.actions], **rule)
        return imagined_successes(model, reward_fn, act, starts, obs_horizon=policy.cfg.obs_horizon, **rule)

    return imagine_rssm


def _sensitivity(cfg, params, skill: str, policy, envs: list, featurizer: Featurizer, imagine,
                 seeds: list[int], base_summary: dict, bar) -> list[dict]:
    """The base policy with action noise, real and imagined, against the base (evaluate.sensitivity_noise)."""
    space = envs[0].action_space
    levels = []
    for noise in cfg.sensitivity_noise:
        task = bar.add_task(f"evaluate {skill} base + action noise {noise}", total=cfg.episodes)
        torch.manual_seed(params.seed)
        noisy = with_action_noise(policy.act_batch, noise, space.low, space.high)
        result = evaluate_policy(envs, lambda c: noisy(torch.as_tensor(c, dtype=torch.float32, device=policy.device)).cpu().numpy(),
                                 featurizer, skill=skill, start_seeds=seeds, max_steps=cfg.max_steps,
                                 execute=policy.cfg.execute, obs_horizon=policy.cfg.obs_horizon,
                                 on_batch=lambda n, t=task: bar.advance(t, n))
        torch.manual_seed(params.seed)
        imagined = imagine(noisy, result)
        levels.append({"noise": noise, **sensitivity_summary(
            base_summary["success_rate"], base_summary["imagination"]["imagined_success_rate"],
            float(np.mean(result.successes)), float(imagined.float().mean()))})
    return levels


def _branching(cfg, params, skill: str, policy, env, featurizer: Featurizer, reward_fn, seeds: list[int]) -> dict:
    """The base policy's first real episodes branched at every decision (evaluate.branch_episodes)."""
    start = time.perf_counter()
    branches = branch_episodes(env, policy.act_batch, featurizer, reward_fn, skill=skill,
                               start_seeds=seeds[:cfg.branch_episodes], noise=cfg.branch_noise,
                               follow_chunks=cfg.branch_follow_chunks, max_steps=cfg.max_steps,
                               execute=policy.cfg.execute, obs_horizon=policy.cfg.obs_horizon,
                               success_threshold=params.finetune.success_threshold,
                               sample_latents=params.finetune.sample_latents, seed=params.seed)
    summary = {"noise": cfg.branch_noise, "follow_chunks": cfg.branch_follow_chunks, **branch_summary(branches),
               "seconds": time.perf_counter() - start}
    scene = summary["by_key"].get("scene", {})
    print(f"branching {skill}: {summary['points']} decisions, scene divergence real "
          f"{scene.get('real', float('nan')):.4f} imagined {scene.get('imagined', float('nan')):.4f} "
          f"(correlation {scene.get('correlation')}); "
          f"{summary['real_flips']} real outcome flips, imagined reward flips with "
          f"{summary['imagined_flip_given_real_flip']}")
    return summary


if __name__ == "__main__":
    run_main(main)

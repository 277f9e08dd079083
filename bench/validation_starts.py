"""Diagnostic: policies in the real simulator and in imagination, from validation starts (not the evaluation ones).

    python bench/validation_starts.py [--skills ...] [--policies base finetuned] [--start-seed 5000]
                                      [--episodes 50] [--repeats 4] [--params params.yaml]

For each skill and each policy file data/policy/<skill>/seed<N>/<name>.pt (or a path with {skill}),
it runs `--episodes` real episodes from seeds start_seed + i, then imagines the same policy from the
filtered first frame of each of them, `--repeats` times, through the prior's modes and through
sampled latents, rewarded by the skill's classifier. It prints the real success rate, both imagined
rates and P(imagined success | real success / failure). Comparing fine-tuning settings here leaves
the evaluation starts (evaluate.start_seed, 1000+) for the final numbers only. Not a test.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from diwa.config import load_stage_params, resolve_device
from diwa.evaluation import evaluate_policy, imagination_calibration
from diwa.policy import load_policy
from diwa.reward import classifier_reward, load_classifier
from diwa.rl.dream import imagined_successes
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import WORLD_MODEL, make_env, repo_root, run_key, skill_spec


def main() -> None:
    """Print real and imagined success on validation starts per skill and policy."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None, help="default: demos.skills")
    parser.add_argument("--policies", nargs="+", default=["base", "finetuned"],
                        help="names in data/policy/<skill>/seed<N>/, or paths containing {skill}")
    parser.add_argument("--seed", type=int, default=None, help="policy seed (default: the first of params seeds)")
    parser.add_argument("--start-seed", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    params = load_stage_params(args.params, ["env", "demos", "evaluate", "finetune"])
    root, seed = repo_root(), params.seeds[0] if args.seed is None else args.seed
    if args.start_seed < params.evaluate.start_seed + params.evaluate.episodes and \
            args.start_seed + args.episodes > params.evaluate.start_seed:
        raise SystemExit(f"--start-seed {args.start_seed}: overlaps the evaluation starts "
                         f"({params.evaluate.start_seed}..{params.evaluate.start_seed + params.evaluate.episodes - 1})")
    device = resolve_device(params.device)
    model, _ = load_world_model(str(root / WORLD_MODEL), device)
    featurizer = Featurizer(model, device)
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
    means: dict[str, list[float]] = {name: [] for name in args.policies}
    print(f"{'skill':20s} {'policy':12s} {'real':>6s} {'im.modes':>9s} {'im.sampled':>11s} {'P(im|real ok)':>14s} "
          f"{'P(im|real fail)':>16s}")
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(params.evaluate.num_envs, args.episodes))]
        classifier, _ = load_classifier(str(root / f"data/reward/{skill}.pt"), device)
        for name in args.policies:
            path = name.format(skill=skill) if "{skill}" in name else str(root / f"data/policy/{run_key(skill, seed)}/{name}.pt")
            policy = load_policy(path, device)
            torch.manual_seed(0)
            result = evaluate_policy(envs, policy.act, featurizer, skill=skill,
                                     start_seeds=range(args.start_seed, args.start_seed + args.episodes),
                                     max_steps=params.evaluate.max_steps, execute=policy.cfg.execute,
                                     obs_horizon=policy.cfg.obs_horizon)
            starts = torch.from_numpy(np.stack(result.start_features)).to(device)
            rates = {}
            for sample in (False, True):
                imagined = imagined_successes(model, classifier_reward(classifier, model), policy.act_batch, starts,
                                              repeats=args.repeats, max_episode_steps=params.evaluate.max_steps,
                                              execute=policy.cfg.execute, obs_horizon=policy.cfg.obs_horizon,
                                              success_threshold=params.finetune.success_threshold,
                                              sample_latents=sample, success_frames=params.finetune.success_frames)
                rates[sample] = imagination_calibration(result.successes, imagined.cpu().numpy())
            real = float(np.mean(result.successes))
            means[name].append(real)
            given = rates[params.finetune.sample_latents]  # the imagination fine-tuning uses

            def fmt(v: float | None) -> str:
                return "—" if v is None else f"{v:.2f}"

            print(f"{skill:20s} {name[-12:]:12s} {real:6.2f} {rates[False]['imagined_success_rate']:9.2f} "
                  f"{rates[True]['imagined_success_rate']:11.2f} {fmt(given['given_real_success']):>14s} "
                  f"{fmt(given['given_real_failure']):>16s}", flush=True)
    print("mean real success:", {name: round(float(np.mean(v)), 3) for name, v in means.items()})


if __name__ == "__main__":
    main()

"""Probe: policies in the real simulator and in imagination, from validation starts (not the evaluation ones).

    python -m bench.probes.validation_starts [--skills ...] [--policies base finetuned '/path/{skill}/online.pt']
                                            [--start-seed 5000] [--episodes 50] [--repeats 4] [--params params.yaml]

For each skill and each policy file data/policy/<skill>/seed<N>/<name>.pt (or a path with {skill}),
it runs `--episodes` real episodes from seeds start_seed + i, then imagines the same policy from the
first frame of each of them, `--repeats` times, as fine-tuning imagines (the evaluate stage's
imagination: imagination.dynamics, data/dynamics.pt, the skill's classifier reward). It prints the real
and imagined success rates and P(imagined success | real success / failure), then, with two policies or
more, whether imagination picks the policy that is best for real and how many policy pairs it orders as
reality does (a tie in either counts as disagreement). A world model that fine-tuning can trust gets the
order right: run it with a policy tuned in imagination (finetuned) and one tuned in the real simulator
(finetune_online at the offline budget) to score a world-model change before screening fine-tuning with it.
Comparing fine-tuning settings here leaves the evaluation starts (evaluate.start_seed, 1000+) for the
final numbers only. Not a test.
"""
from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from bench.probes.common import cell, open_probe, policy_path
from diwa.evaluation import evaluate_from_starts, imagination_calibration
from diwa.policy import load_policy
from stages.common import make_env, repo_root, skill_imagination, skill_spec
from stages.evaluate import imagine_from_real_starts  # the evaluate stage's imagination, unchanged


def main() -> None:
    """Print real and imagined success on validation starts per skill and policy, and imagination's ranking."""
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
    if args.repeats < 1 or args.episodes < 1:
        parser.error("--repeats and --episodes must be >= 1")
    probe = open_probe(args, args.episodes)
    params, root, seed, cfg, featurizer, env_cfg = (probe.params, probe.root, probe.seed, probe.cfg, probe.featurizer,
                                                    probe.env_cfg)
    model, device = featurizer.model, featurizer.device
    means: dict[str, list[float]] = {name: [] for name in args.policies}
    agree = pairs = picked = skills = 0
    print(f"imagination: dynamics {params.imagination.dynamics}, reward {params.imagination.reward}")
    print(f"{'skill':20s} {'policy':12s} {'real':>6s} {'imagined':>9s} {'P(im|real ok)':>14s} {'P(im|real fail)':>16s}")
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(cfg.num_envs, args.episodes))]
        real, imagined = {}, {}
        for name in args.policies:
            policy = load_policy(str(policy_path(root, name, skill, seed)), device)
            result = evaluate_from_starts(envs, policy, featurizer, skill=skill, cfg=cfg, seed=seed)
            torch.manual_seed(seed)
            imagination = skill_imagination(params.imagination, model, spec, skill, policy, root)
            outcomes = imagine_from_real_starts(imagination, policy, result, cfg.imagined_repeats, cfg.max_steps)
            rates = imagination_calibration(result.successes, outcomes.cpu().numpy())
            real[name], imagined[name] = float(np.mean(result.successes)), rates["imagined_success_rate"]
            means[name].append(real[name])
            print(f"{skill:20s} {name[-12:]:12s} {real[name]:6.2f} {imagined[name]:9.2f} "
                  f"{cell(rates['given_real_success'], 14)} {cell(rates['given_real_failure'], 16)}", flush=True)
        if len(args.policies) > 1:
            skills += 1
            for a, b in itertools.combinations(args.policies, 2):
                pairs += 1
                agree += (real[a] - real[b]) * (imagined[a] - imagined[b]) > 0
            chosen = max(args.policies, key=lambda n: imagined[n])
            picked += real[chosen] == max(real.values())
            print(f"{'':20s} imagination picks {chosen[-12:]} ({real[chosen]:.2f} real; best {max(real.values()):.2f})")
    print("mean real success:", {name[-12:]: round(float(np.mean(v)), 3) for name, v in means.items()})
    if pairs:
        print(f"policy pairs imagination orders as reality does: {agree} of {pairs}; "
              f"its pick is the real best on {picked} of {skills} skills")


if __name__ == "__main__":
    main()

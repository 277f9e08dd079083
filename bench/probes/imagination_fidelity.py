"""Probe: how faithful is fine-tuning's imagination? Real episodes from validation starts beside their imagination.

    python -m bench.probes.imagination_fidelity [--skills S ...] [--policies base ...] [--start-seed 5000]
        [--episodes 50] [--repeats 4] [--noise 0.3 ...] [--branch-episodes 10] [--branch-noise 0.3]
        [--follow-chunks 2] [--json OUT] [--params params.yaml] [--threads N]

For each skill and policy, `--episodes` real episodes run from seeds start_seed + i (validation starts,
refused where they overlap the evaluate stage's), and the imagination that finetune and evaluate build
from params (`imagination`: dynamics, reward, success rule) is checked against them:

- imagined: the policy in imagination from each real first frame, `--repeats` times: its success rate
  and P(imagined success | real success / real failure) (the evaluate stage's `imagination` block);
- replay: each real episode's executed actions replayed open loop in imagination from its start: the
  same two conditionals, with the policy's sampling noise taken out (same actions, real vs imagined);
- filtered: the success rule on the real episode's own filtered frames, the dynamics taken out too:
  P(fires | real failure) is the reward's false-alarm rate on the policy's real states;
- sensitivity (the first of --policies, per --noise): that policy with N(0, noise^2) on every action,
  real and imagined: both success drops and imagined / real (1: imagination sees the whole drop);
- branching (the first of --policies, its first --branch-episodes real episodes): every decision's
  chunk against the same chunk plus N(0, branch_noise^2), followed by --follow-chunks policy chunks,
  for real (simulator state restored) and in the RSSM prior's imagination (diwa.evaluation.branching):
  mean divergence real / imagined per obs key and its correlation, real outcome flips and how often
  the imagined reward flips with them (and without them).

Seeded as the evaluate stage seeds: torch.manual_seed(seed) before every real and every imagined pass.
Not a test.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.probes.common import cell, open_probe, policy_path
from diwa.evaluation import EvalResult, evaluate_from_starts, evaluate_policy, imagination_calibration
from diwa.evaluation.branching import branch_episodes, branch_summary, supports_branching
from diwa.evaluation.sensitivity import sensitivity_summary, with_action_noise
from diwa.evaluation.fidelity import reward_on_real_frames
from diwa.evaluation.rollout import numpy_act
from diwa.imagination import Imagination, RewardFn
from diwa.policy import load_policy
from diwa.world_model.featurizer import Featurizer
from stages.common import feature_reward, make_env, repo_root, skill_imagination, skill_spec, write_json
from stages.evaluate import imagine_from_real_starts

BLOCKS = ("imagined", "replay", "filtered")


@dataclass
class Skill:
    """One skill's probe setting: its envs, the evaluation settings at the validation starts, the shared models."""

    name: str
    spec: Any
    envs: list
    featurizer: Featurizer
    params: Any
    cfg: Any  # EvaluateConfig at the validation starts
    seed: int  # the policy seed, and torch's before every pass
    root: Path

    def imagination(self, policy: Any) -> tuple[Imagination, RewardFn]:
        """The params' imagination for this policy, and its reward on features (the filtered and branch checks')."""
        imagination = skill_imagination(self.params.imagination, self.featurizer.model, self.spec, self.name, policy,
                                        self.root)
        return imagination, feature_reward(self.params.imagination, imagination, self.spec, self.name, self.root,
                                           policy.device)


def imagined_block(skill: Skill, imagination: Imagination, policy: Any, result: EvalResult,
                   act: Any = None, replay: bool = False) -> dict:
    """imagination_calibration of the policy (or `act`, or the replayed actions) imagined from the real starts."""
    torch.manual_seed(skill.seed)
    imagined = imagine_from_real_starts(imagination, policy, result, skill.cfg.imagined_repeats, skill.cfg.max_steps,
                                        act=act, replay=replay)  # (R, N)
    return imagination_calibration(result.successes, imagined.cpu().numpy())


def policy_blocks(skill: Skill, policy: Any, imagination: Imagination, reward_fn: RewardFn) -> dict:
    """Real episodes of one policy and its imagined, replay and filtered blocks."""
    result = evaluate_from_starts(skill.envs, policy, skill.featurizer, skill=skill.name, cfg=skill.cfg,
                                  seed=skill.seed)
    rule = skill.params.imagination
    return {"real": result.summary(),
            "imagined": imagined_block(skill, imagination, policy, result),
            "replay": imagined_block(skill, imagination, policy, result, replay=True),
            "filtered": reward_on_real_frames(reward_fn, result, execute=policy.cfg.execute,
                                              success_threshold=rule.success_threshold,
                                              success_frames=rule.success_frames, device=policy.device)}


def sensitivity(skill: Skill, policy: Any, imagination: Imagination, base: dict, noises: list[float]) -> list[dict]:
    """The policy with action noise, real and imagined from the same starts, against the noiseless one."""
    space = skill.envs[0].action_space
    starts = [skill.cfg.start_seed + i for i in range(skill.cfg.episodes)]
    levels = []
    for noise in noises:
        torch.manual_seed(skill.seed)
        noisy = with_action_noise(policy.act_batch, noise, space.low, space.high)
        result = evaluate_policy(skill.envs, numpy_act(noisy, policy.device), skill.featurizer, skill=skill.name,
                                 start_seeds=starts, max_steps=skill.cfg.max_steps, execute=policy.cfg.execute,
                                 obs_horizon=policy.cfg.obs_horizon)
        imagined = imagined_block(skill, imagination, policy, result, act=noisy)
        levels.append({"noise": noise, **sensitivity_summary(
            base["real"]["success_rate"], base["imagined"]["imagined_success_rate"],
            float(np.mean(result.successes)), imagined["imagined_success_rate"])})
    return levels


def branching(skill: Skill, policy: Any, reward_fn: RewardFn, seeds: list[int], noise: float,
              follow_chunks: int) -> dict:
    """diwa.evaluation.branching's summary of the policy's first real episodes, branched at every decision."""
    start = time.perf_counter()
    branches = branch_episodes(skill.envs[0], policy.act_batch, skill.featurizer, reward_fn, skill=skill.name,
                               start_seeds=seeds, noise=noise, follow_chunks=follow_chunks,
                               max_steps=skill.cfg.max_steps, execute=policy.cfg.execute,
                               obs_horizon=policy.cfg.obs_horizon,
                               success_threshold=skill.params.imagination.success_threshold, seed=skill.seed)
    return {"episodes": len(seeds), "noise": noise, "follow_chunks": follow_chunks, **branch_summary(branches),
            "seconds": time.perf_counter() - start}


def print_header() -> None:
    """The column heads of the per-policy rows."""
    group = "".join(f"  {b:<22s}" for b in BLOCKS)
    cols = "".join(f"  {'rate':>6s} {'|ok':>6s} {'|fail':>7s}" for _ in BLOCKS)
    print(f"{'':12s} {'':>6s}{group}\n{'policy':12s} {'real':>6s}{cols}")


def print_row(name: str, blocks: dict) -> None:
    """One policy: real success, then per block the rate and P(success | real success / failure)."""
    cells = "".join(f"  {cell(blocks[b]['imagined_success_rate'])} {cell(blocks[b]['given_real_success'])} "
                    f"{cell(blocks[b]['given_real_failure'], 7)}" for b in BLOCKS)
    print(f"{name[-12:]:12s} {blocks['real']['success_rate']:6.2f}{cells}", flush=True)


def print_sensitivity(name: str, levels: list[dict]) -> None:
    """One line per noise level: real and imagined success and drops, and their ratio."""
    for level in levels:
        print(f"  {name[-12:]} + action noise {level['noise']}: real {level['real_success_rate']:.2f} "
              f"(drop {level['real_drop']:+.2f}), imagined {level['imagined_success_rate']:.2f} "
              f"(drop {level['imagined_drop']:+.2f}), imagined / real drop {cell(level['drop_ratio'], 0)}")


def print_branching(name: str, summary: dict) -> None:
    """Branching's decisions, divergences per obs key, and outcome flips."""
    keys = "; ".join(f"{k} real {v['real']:.4f} imagined {v['imagined']:.4f} (corr {cell(v['correlation'], 0)})"
                     for k, v in summary["by_key"].items())
    with_flip, without = (cell(summary[f"imagined_flip_given_{k}"], 0) for k in ("real_flip", "no_real_flip"))
    print(f"  {name[-12:]} branched ({summary['episodes']} episodes, noise {summary['noise']}, "
          f"{summary['follow_chunks']} follow chunks, RSSM prior): {summary['points']} decisions; divergence {keys}; "
          f"{summary['real_flips']} real flips, imagined reward flips with {with_flip} of them, {without} of the rest "
          f"({summary['seconds']:.0f} s)")


def mean_blocks(rows: list[dict]) -> dict:
    """The printed rates of one policy averaged over skills (undefined ones left out; None where none is defined)."""
    def mean(values: list) -> float | None:
        defined = [v for v in values if v is not None]
        return float(np.mean(defined)) if defined else None

    keys = ("imagined_success_rate", "given_real_success", "given_real_failure")
    return {"real": {"success_rate": mean([r["real"]["success_rate"] for r in rows])},
            **{b: {k: mean([r[b][k] for r in rows]) for k in keys} for b in BLOCKS}}


def probe_skill(skill: Skill, policies: list[str], args: argparse.Namespace, branch_seeds: list[int]) -> dict:
    """Every block of one skill, printed as a table; the numbers as a dict."""
    out: dict = {"policies": {}}
    print(f"== {skill.name}")
    print_header()
    first = None
    for name in policies:
        policy = load_policy(str(policy_path(skill.root, name, skill.name, skill.seed)), skill.featurizer.device)
        imagination, reward_fn = skill.imagination(policy)
        if first is None:  # sensitivity and branching probe the first policy
            first = (policy, imagination, reward_fn)
        out["policies"][name] = policy_blocks(skill, policy, imagination, reward_fn)
        print_row(name, out["policies"][name])
    policy, imagination, reward_fn = first
    if args.noise:
        out["sensitivity"] = sensitivity(skill, policy, imagination, out["policies"][policies[0]], args.noise)
        print_sensitivity(policies[0], out["sensitivity"])
    if branch_seeds and supports_branching(skill.envs[0]):
        out["branching"] = branching(skill, policy, reward_fn, branch_seeds, args.branch_noise, args.follow_chunks)
        print_branching(policies[0], out["branching"])
    elif branch_seeds:
        print(f"  branching skipped: {type(skill.envs[0]).__name__} cannot restore simulator states")
    return out


def parse_args() -> argparse.Namespace:
    """The probe's flags."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None, help="default: demos.skills")
    parser.add_argument("--policies", nargs="+", default=["base"],
                        help="names in data/policy/<skill>/seed<N>/, or paths containing {skill}; "
                             "sensitivity and branching use the first")
    parser.add_argument("--seed", type=int, default=None, help="policy seed (default: the first of params seeds)")
    parser.add_argument("--start-seed", type=int, default=5000, help="first validation start (never evaluate's)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=4, help="imagined episodes per real start")
    parser.add_argument("--noise", type=float, nargs="*", default=[0.3],
                        help="action-noise stds of the sensitivity check (none: skip)")
    parser.add_argument("--branch-episodes", type=int, default=10, help="real episodes branched (0: skip)")
    parser.add_argument("--branch-noise", type=float, default=0.3, help="std of the noise on the branched chunk")
    parser.add_argument("--follow-chunks", type=int, default=2, help="policy chunks after the branched one")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the numbers to this JSON file")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.repeats < 1 or args.episodes < 1 or args.branch_episodes < 0:
        parser.error("--repeats and --episodes must be >= 1, --branch-episodes >= 0")
    return args


def main() -> None:
    """Print per skill and policy real success beside imagination's: imagined, replay, filtered, noise, branching."""
    args = parse_args()
    probe = open_probe(args, max(args.episodes, args.branch_episodes))
    params, root, seed, seeds, cfg = probe.params, probe.root, probe.seed, probe.seeds, probe.cfg
    featurizer, env_cfg = probe.featurizer, probe.env_cfg
    rule = params.imagination
    print(f"imagination: dynamics {rule.dynamics}, reward {rule.reward}, threshold {rule.success_threshold}; "
          f"{args.episodes} real episodes from seed {args.start_seed}, {args.repeats} imagined per start; "
          "|ok / |fail: P(imagined success | real success / failure)")
    results: dict = {}
    for name in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, name)
        envs = [make_env(spec, env_cfg, skill=name) for _ in range(min(cfg.num_envs, args.episodes))]
        skill = Skill(name, spec, envs, featurizer, params, cfg, seed, root)
        results[name] = probe_skill(skill, args.policies, args, seeds[:args.branch_episodes])
    if len(results) > 1:
        print(f"== mean over {len(results)} skills")
        print_header()
        for name in args.policies:
            print_row(name, mean_blocks([r["policies"][name] for r in results.values()]))
    if args.json:
        write_json(Path(args.json), {"imagination": rule.model_dump(), "policy_seed": seed,
                                     "start_seed": args.start_seed, "episodes": args.episodes,
                                     "repeats": args.repeats, "skills": results})
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

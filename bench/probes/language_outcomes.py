"""Probe: when a language model fails an instruction, did it do another skill or nothing?

    python -m bench.probes.language_outcomes [--model planner] [--episodes 20] [--start-seed 6000] [--split train]

Each skill's instruction (its `--split` phrasings in turn) runs `--episodes` real episodes from the validation
starts with one of evaluate_language's models (data/language/*.pt). An episode is *ok* (the skill's oracle), *wrong*
(another skill's oracle fired at some frame: the instruction was read as that skill) or *nothing*. Few wrong ones
mean the model follows instructions and fails at executing them. Not a test; ~40 s per model at 20 episodes.
"""
from __future__ import annotations

import argparse
import collections

import torch

from bench.probes.common import open_probe
from diwa.envs import get_env_spec
from diwa.evaluation.rollout import evaluate_policy
from stages.common import make_env, repo_root
from stages.evaluate_language import SPLITS, _models
from stages.train_planner import load_instructions


def main() -> None:
    """Print ok / wrong (and which skill) / nothing per skill, then the totals."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--model", default="planner", help="planner, policy, finetuned or gaussian")
    parser.add_argument("--split", default="train", choices=SPLITS)
    parser.add_argument("--start-seed", type=int, default=6000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    probe = open_probe(args, args.episodes, sections=["language"])
    params, featurizer = probe.params, probe.featurizer
    models = _models(probe.root, params.language, featurizer.device)
    if args.model not in models:
        raise SystemExit(f"--model: {args.model!r} is not trained here (have {', '.join(models)})")
    bind, execute, obs_horizon, skills = models[args.model]
    spec = get_env_spec(params.env.name)
    oracles = {s: spec.skills[s].success for s in skills}  # each skill's success (start scene, scene now)
    table = load_instructions(probe.root, skills, args.split)
    totals: collections.Counter = collections.Counter()
    for skill in skills:
        envs = [make_env(spec, probe.env_cfg, skill=skill)
                for _ in range(min(params.evaluate.num_envs, len(probe.seeds)))]
        phrasings = table.rows[skills.index(skill)]
        torch.manual_seed(params.seed)
        outcomes: collections.Counter = collections.Counter()
        for lo in range(0, len(probe.seeds), len(envs)):
            batch = probe.seeds[lo: lo + len(envs)]
            pick = [phrasings[(lo + i) % len(phrasings)] for i in range(len(batch))]
            result = evaluate_policy(envs, bind(table, pick), featurizer, skill=skill, start_seeds=batch,
                                     max_steps=params.evaluate.max_steps, execute=execute, obs_horizon=obs_horizon)
            for obs, ok in zip(result.observations, result.successes):
                scene = obs["scene"]  # (L+1, K)
                others = [s for s in skills
                          if s != skill and any(oracles[s](scene[0], frame) for frame in scene[1:])]
                outcomes["ok" if ok else "wrong: " + "+".join(others) if others else "nothing"] += 1
        for env in envs:
            env.close()
        print(f"{skill:18s} " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())), flush=True)
        totals.update({k.split(":")[0]: v for k, v in outcomes.items()})
    print("total " + ", ".join(f"{k} {v}" for k, v in sorted(totals.items())))


if __name__ == "__main__":
    main()

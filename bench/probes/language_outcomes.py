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

from bench.probes.common import validation_seeds
from diwa import paths
from diwa.config import load_stage_params, resolve_device
from diwa.envs.skills import SKILLS
from diwa.evaluation.rollout import evaluate_policy
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, skill_spec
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
    torch.set_num_threads(args.threads)
    root = repo_root()
    params = load_stage_params(args.params, ["env", "demos", "language", "evaluate"])
    device = resolve_device(params.device)
    models = _models(root, params.language, device)
    if args.model not in models:
        raise SystemExit(f"--model: {args.model!r} is not trained here (have {', '.join(models)})")
    bind, execute, obs_horizon, skills = models[args.model]
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
    table = load_instructions(root, skills, args.split)
    seeds = validation_seeds(params.evaluate, args.start_seed, args.episodes)
    totals: collections.Counter = collections.Counter()
    for skill in skills:
        envs = [make_env(skill_spec(params.env.name, skill), env_cfg, skill=skill)
                for _ in range(min(params.evaluate.num_envs, len(seeds)))]
        phrasings = table.rows[skills.index(skill)]
        torch.manual_seed(params.seed)
        outcomes: collections.Counter = collections.Counter()
        for lo in range(0, len(seeds), len(envs)):
            batch = seeds[lo: lo + len(envs)]
            pick = [phrasings[(lo + i) % len(phrasings)] for i in range(len(batch))]
            result = evaluate_policy(envs, bind(table, pick), featurizer, skill=skill, start_seeds=batch,
                                     max_steps=params.evaluate.max_steps, execute=execute, obs_horizon=obs_horizon)
            for obs, ok in zip(result.observations, result.successes):
                scene = obs["scene"]  # (L+1, K)
                others = [s for s in skills if s != skill and s in SKILLS
                          and any(SKILLS[s].success(scene[0], frame) for frame in scene[1:])]
                outcomes["ok" if ok else "wrong: " + "+".join(others) if others else "nothing"] += 1
        for env in envs:
            env.close()
        print(f"{skill:18s} " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())), flush=True)
        totals.update({k.split(":")[0]: v for k, v in outcomes.items()})
    print("total " + ", ".join(f"{k} {v}" for k, v in sorted(totals.items())))


if __name__ == "__main__":
    main()

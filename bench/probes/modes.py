"""Probe: does the mode recogniser name the experts' strategies, and which modes does a policy keep?

    python -m bench.probes.modes [--skills S ...] [--expert-episodes 40] [--expert-seed 5000] [--demos]
        [--policies base ...] [--episodes 0] [--start-seed 5000] [--seed N] [--json OUT] [--params params.yaml]
        [--threads N]

- experts: `--expert-episodes` fresh expert episodes per skill, episode i reset with seed expert_seed + i and the
  expert drawing from default_rng(expert_seed + i) (demos.expert_noise, demos.max_steps): the recogniser's accuracy
  on the successful ones against the strategy each expert drew, and how many it called "between";
- `--demos`: the same on data/demos/<skill>.hdf5, with each demo's recorded strategy; a file from before
  strategies were recorded is relabelled by re-running collect_demos' expert draws (same seed and attempt order)
  and keeping a label only where the replayed episode's actions equal the stored ones;
- `--episodes` > 0: each `--policies` policy from that many validation starts (as the evaluate stage runs it):
  its success and the modes of its successful episodes beside the demos' (diwa.evaluation.modes.mode_coverage).
Not a test.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from bench.probes.common import cell, open_probe, policy_path
from diwa import paths
from diwa.config import load_stage_params
from diwa.data.collect import demo_episodes, record_episode
from diwa.data.hdf5 import EpisodeReader
from diwa.evaluation import evaluate_from_starts
from diwa.evaluation.modes import BETWEEN, RULES, mode_coverage, recognise_mode, rollout_modes
from diwa.policy import load_policy
from stages.common import make_env, repo_root, skill_spec, write_json


def expert_block(spec: Any, env: Any, skill: str, episodes: int, start: int, noise: float, max_steps: int) -> dict:
    """The recogniser on fresh expert episodes of `skill`: accuracy, per-strategy counts, calls of BETWEEN."""
    truth, called = [], []
    for i in range(episodes):
        rng = np.random.default_rng(start + i)
        episode, ok = record_episode(env, lambda e: spec.make_expert(skill, e, rng, noise), seed=start + i,
                                     max_steps=max_steps, options={"skill": skill}, post_success_steps=5)
        if ok:
            truth.append(episode.strategy)
            called.append(recognise_mode(skill, episode.obs))
    return {"episodes": episodes, "successful": len(truth), **_scores(skill, truth, called)}


def _scores(skill: str, truth: list[str], called: list[str]) -> dict:
    """Accuracy, per true strategy its count and accuracy, and the BETWEEN calls."""
    right = [t == c for t, c in zip(truth, called)]
    per = {m: {"n": truth.count(m), "accuracy": float(np.mean([r for t, r in zip(truth, right) if t == m]))
               if m in truth else None} for m in RULES[skill].modes}
    return {"accuracy": float(np.mean(right)) if right else None, "by_strategy": per,
            "between": called.count(BETWEEN)}


def demo_labels(root: Path, params: Any, spec: Any, env: Any, skill: str) -> tuple[list[str | None], list[dict]]:
    """Each demo's strategy (recorded, or replayed from collect_demos' draws where the actions match) and obs."""
    with EpisodeReader(root / paths.demos(skill), kind="demos", skill=skill) as demos:
        stored = list(demos)
    labels = [e.strategy for e in stored]
    if all(y is None for y in labels):
        cfg = params.demos
        replayed = demo_episodes(spec, env, skill, episodes=len(stored), max_steps=cfg.max_steps, seed=params.seed,
                                 noise=cfg.expert_noise, post_success_steps=cfg.post_success_steps,
                                 keep_failures=cfg.keep_failures)
        labels = [r.strategy if np.array_equal(r.actions, s.actions.astype(r.actions.dtype)) else None
                  for r, s in zip(replayed, stored)]
    return labels, [e.obs for e in stored]


def print_row(name: str, block: dict) -> None:
    """One line: accuracy overall and per strategy, BETWEEN calls."""
    per = "  ".join(f"{m} {b['n']:3d} {cell(b['accuracy'])}" for m, b in block["by_strategy"].items())
    unlabelled = f", {block['unlabelled']} unlabelled" if block.get("unlabelled") else ""
    print(f"  {name:8s} n {block['n']:3d}  accuracy {cell(block['accuracy'])}  {per}  between {block['between']}"
          f"{unlabelled}", flush=True)


def parse_args() -> argparse.Namespace:
    """The probe's flags."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None, help="default: demos.skills")
    parser.add_argument("--expert-episodes", type=int, default=40)
    parser.add_argument("--expert-seed", type=int, default=5000, help="first reset seed of the expert episodes")
    parser.add_argument("--demos", action="store_true", help="also score the recogniser on data/demos")
    parser.add_argument("--policies", nargs="+", default=["base"])
    parser.add_argument("--episodes", type=int, default=0, help="policy episodes per skill (0: no policies)")
    parser.add_argument("--start-seed", type=int, default=5000, help="first validation start (never evaluate's)")
    parser.add_argument("--seed", type=int, default=None, help="policy seed (default: the first of params seeds)")
    parser.add_argument("--json", default=None, metavar="OUT")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    args.repeats = 0  # open_probe's imagined repeats: none here
    return args


def main() -> None:
    """Print the recogniser's accuracy per skill (experts, demos) and the policies' mode coverage."""
    args = parse_args()
    params = load_stage_params(args.params, ["env", "demos", "evaluate"])
    root = repo_root()
    probe = open_probe(args, args.episodes) if args.episodes > 0 else None
    results: dict = {}
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        env = make_env(spec, params.env.model_copy(update={"obs_keys": ["proprio", "scene"]}), skill=skill)
        print(f"== {skill} ({' / '.join(RULES[skill].modes)})")
        out: dict = {}
        if args.expert_episodes > 0:
            out["experts"] = expert_block(spec, env, skill, args.expert_episodes, args.expert_seed,
                                          params.demos.expert_noise, params.demos.max_steps)
            print_row("experts", {"n": out["experts"]["successful"], **out["experts"]})
        labels: list[str | None] = []
        accuracy = None
        if args.demos or probe is not None:
            labels, obs = demo_labels(root, params, spec, env, skill)
            known = [(y, o) for y, o in zip(labels, obs) if y is not None]
            out["demos"] = {"n": len(known), "unlabelled": len(labels) - len(known),
                            **_scores(skill, [y for y, _ in known], [recognise_mode(skill, o) for _, o in known])}
            accuracy = out["demos"]["accuracy"]
            print_row("demos", out["demos"])
        if probe is not None:
            envs = [make_env(spec, probe.env_cfg, skill=skill) for _ in range(min(probe.cfg.num_envs, args.episodes))]
            for name in args.policies:
                policy = load_policy(str(policy_path(root, name, skill, probe.seed)), probe.featurizer.device)
                result = evaluate_from_starts(envs, policy, probe.featurizer, skill=skill, cfg=probe.cfg,
                                              seed=probe.seed)
                modes = mode_coverage(RULES[skill].modes, rollout_modes(skill, result.observations, result.successes),
                                      labels, accuracy)
                out[name] = {"real": result.summary(), "modes": modes}
                shares = " / ".join(cell(modes["demo_share"][m], 0) for m in modes["modes"])
                kept = " / ".join(cell(modes["rollout_share"][m], 0) for m in modes["modes"])
                print(f"  {name:8s} success {result.summary()['success_rate']:.2f} ({modes['rollouts']} of "
                      f"{len(result.successes)}); demos {shares}; successful episodes {kept}, between "
                      f"{cell(modes['between'], 0)}", flush=True)
        results[skill] = out
    if args.json:
        write_json(Path(args.json), {"expert_seed": args.expert_seed, "start_seed": args.start_seed,
                                     "skills": results})
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Stage collect_demos: scripted expert demonstrations of one skill → data/demos/<skill>.hdf5."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash
from diwa.data.collect import DemoStats, demo_episodes
from diwa.data.hdf5 import EpisodeWriter
from diwa.tracking import stage_run
from stages.common import make_env, parse_args, progress, repo_root, run_main, skill_argument, skill_spec, write_json



def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__, argv, skill_argument("skill to demonstrate (one of demos.skills)"))
    params = load_stage_params(args.params, ["env", "demos", "tracking"], args.overrides)
    root = repo_root()
    spec = skill_spec(params.env.name, args.skill)
    cfg = params.demos
    env = make_env(spec, params.env, skill=args.skill)
    phash = params_hash(params, ["env", "demos"])
    section = {"seed": params.seed, "env": params.env.model_dump(), "demos": cfg.model_dump(exclude={"skills"})}
    with stage_run("collect_demos", repo_root=root, cfg=params.tracking, params=section, skill=args.skill,
                   params_hash=phash) as run:
        stats, lengths = DemoStats(), []
        attrs = {"seed": params.seed, "obs_keys": list(params.env.obs_keys), **params.env.options}
        with EpisodeWriter(root / paths.demos(args.skill), kind="demos", env_name=spec.name,
                           skill=args.skill, params_hash=phash, attrs=attrs) as writer, progress() as bar:
            task = bar.add_task(f"demos {args.skill}", total=cfg.episodes)
            for episode in demo_episodes(spec, env, args.skill, episodes=cfg.episodes, max_steps=cfg.max_steps,
                                         seed=params.seed, noise=cfg.expert_noise,
                                         post_success_steps=cfg.post_success_steps,
                                         keep_failures=cfg.keep_failures, stats=stats):
                writer.add(episode)
                lengths.append(episode.length)
                bar.advance(task)
        metrics = {"episodes": cfg.episodes, "expert_success_rate": stats.success_rate, "attempts": stats.attempts,
                   "mean_length": float(np.mean(lengths)), "max_length": int(np.max(lengths))}
        write_json(root / paths.metrics("demos", args.skill), metrics)
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_main(main)

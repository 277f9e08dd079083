"""Stage collect_play: task-agnostic play episodes → data/play.hdf5, data/metrics/play.json."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash
from diwa.data.collect import motion_fraction, play_episodes
from diwa.data.hdf5 import EpisodeWriter
from diwa.envs import get_env_spec
from diwa.tracking import stage_run
from stages.common import make_env, parse_args, progress, repo_root, run_main, save_figure, write_json


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__, argv)
    params = load_stage_params(args.params, ["env", "play", "tracking"], args.overrides)
    root = repo_root()
    spec = get_env_spec(params.env.name)
    env = make_env(spec, params.env)
    phash = params_hash(params, ["env", "play"])
    section = {"seed": params.seed, "env": params.env.model_dump(), "play": params.play.model_dump()}
    with stage_run("collect_play", repo_root=root, cfg=params.tracking, params=section, params_hash=phash) as run:
        tracked_keys = {key for key, _ in spec.tracked_objects.values()}
        tracked_obs: list[dict[str, np.ndarray]] = []  # vector keys only, for the motion statistics
        attrs = {"seed": params.seed, "obs_keys": list(params.env.obs_keys), **params.env.options}
        with EpisodeWriter(root / paths.PLAY, kind="play", env_name=spec.name, params_hash=phash,
                           attrs=attrs) as writer, progress() as bar:
            task = bar.add_task("play episodes", total=params.play.episodes)
            episodes = play_episodes(spec, env, episodes=params.play.episodes, steps=params.play.steps_per_episode,
                                     seed=params.seed, noise=params.play.noise,
                                     agent_options=params.play.agent_options)
            for i, episode in enumerate(episodes):
                writer.add(episode)
                tracked_obs.append({k: v for k, v in episode.obs.items() if k in tracked_keys})
                bar.advance(task)
                run.log_metrics({"episodes_done": i + 1}, step=i)
        frames = params.play.episodes * params.play.steps_per_episode
        motion = motion_fraction(tracked_obs, spec.tracked_objects)
        metrics = {"frames": frames, "episodes": params.play.episodes, "object_motion_fraction": motion}
        write_json(root / paths.metrics("play"), metrics)
        run.log_metrics(metrics)
        if motion:
            plot = root / paths.plot("play_motion")
            save_figure(_motion_plot(motion), plot)
            run.log_artifact(plot)


def _motion_plot(motion: dict[str, float]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar(list(motion), [100 * v for v in motion.values()], color="tab:blue")
    ax.axhline(5, color="tab:red", linestyle="--", linewidth=1, label="5% target")
    ax.set_ylabel("% of play frames moving")
    ax.set_title("Object motion in play data")
    ax.tick_params(axis="x", rotation=45)
    ax.legend()
    return fig


if __name__ == "__main__":
    run_main(main)

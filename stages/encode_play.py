"""Stage encode_play: play episodes through the frozen world model → data/latents/play.hdf5.

Each play episode becomes obs/features (T, D) with the observations the env's oracles read kept beside them
(EnvSpec.oracle_keys; PlayTable: obs/scene): the reward classifier labels play frames with the oracles on them.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import Episode, EpisodeReader, EpisodeWriter, file_digest
from diwa.envs import get_env_spec, oracle_keys
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import parse_args, progress, repo_root, run_main, write_json

BATCH = 16  # episodes filtered at once


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "tracking"], args.overrides)
    root = repo_root()
    device = resolve_device(params.device, params.matmul_precision)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    keys = list(model.obs_shapes)
    oracle = oracle_keys(get_env_spec(params.env.name))  # kept beside the features: train_classifier's labels
    phash = params_hash(params, ["env"])
    with stage_run("encode_play", repo_root=root, cfg=params.tracking, params={"seed": params.seed},
                   params_hash=phash) as run, \
            EpisodeReader(root / paths.PLAY, kind="play", required_obs=sorted(set(keys) | set(oracle))) as reader:
        attrs = {"world_model_digest": file_digest(root / paths.WORLD_MODEL), "feat_dim": featurizer.feat_dim,
                 "source": paths.PLAY}
        frames = 0
        with EpisodeWriter(root / paths.PLAY_LATENTS, kind="latents", env_name=reader.attrs["env_name"], skill="play",
                           params_hash=phash, attrs=attrs) as writer, progress() as bar:
            task = bar.add_task("encode play", total=reader.num_episodes)
            for lo in range(0, reader.num_episodes, BATCH):
                episodes = [reader.episode(i) for i in range(lo, min(lo + BATCH, reader.num_episodes))]
                for length in {e.length for e in episodes}:  # equal lengths batch together
                    group = [e for e in episodes if e.length == length]
                    feats = featurizer.filter_batch({k: np.stack([e.obs[k] for e in group]) for k in keys},
                                                    np.stack([e.actions for e in group]))  # (B, T, D)
                    for e, f in zip(group, feats):
                        writer.add(Episode(obs={"features": f, **{k: e.obs[k] for k in oracle}}, actions=e.actions,
                                           states=e.states))
                        frames += e.length
                bar.advance(task, len(episodes))
        metrics = {"episodes": reader.num_episodes, "frames": frames, "feat_dim": featurizer.feat_dim}
        write_json(root / paths.metrics("latents", "play"), metrics)
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_main(main)

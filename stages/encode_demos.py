"""Stage encode_demos: one skill's demos through the frozen world model → data/latents/<skill>.hdf5.

Each demo becomes obs/features (T, D) = concat(h, z) of the filtered posterior, with its actions,
simulator states and per-frame success; /start_features (N, D) holds every demo's first frame
(start states for imagination).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import Episode, EpisodeReader, EpisodeWriter, file_digest
from diwa.errors import DataError
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import parse_args, progress, repo_root, run_main, skill_argument, write_json




def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill whose demos to encode"))
    params = load_stage_params(args.params, ["env", "tracking"], args.overrides)
    root = repo_root()
    device = resolve_device(params.device, params.matmul_precision)
    model, ckpt = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    source = root / paths.demos(args.skill)
    phash = params_hash(params, ["env"])
    section = {"seed": params.seed, "device": params.device, "skill": args.skill}
    with stage_run("encode_demos", repo_root=root, cfg=params.tracking, params=section, skill=args.skill,
                   params_hash=phash) as run, \
            EpisodeReader(source, kind="demos", skill=args.skill, required_obs=list(model.obs_shapes)) as reader:
        if reader.num_episodes == 0:
            raise DataError(f"{paths.demos(args.skill)}: holds no demonstrations; re-run collect_demos@{args.skill}")
        attrs = {"world_model_digest": file_digest(root / paths.WORLD_MODEL), "feat_dim": featurizer.feat_dim,
                 "source": str(source.relative_to(root))}
        out = root / paths.latents(args.skill)
        starts, lengths = [], []
        with EpisodeWriter(out, kind="latents", env_name=reader.attrs["env_name"], skill=args.skill,
                           params_hash=phash, attrs=attrs) as writer, progress() as bar:
            task = bar.add_task(f"encode {args.skill}", total=reader.num_episodes)
            for demo in reader:
                feats = featurizer.filter({k: demo.obs[k] for k in model.obs_shapes}, demo.actions)  # (T, D)
                writer.add(Episode(obs={"features": feats}, actions=demo.actions, states=demo.states,
                                   success=demo.success))
                starts.append(feats[0])
                lengths.append(demo.length)
                bar.advance(task)
            writer.add_array("start_features", np.stack(starts))  # (N, D)
        metrics = {"episodes": len(lengths), "frames": int(sum(lengths)), "feat_dim": featurizer.feat_dim}
        write_json(root / paths.metrics("latents", args.skill), metrics)
        run.log_metrics(metrics)


if __name__ == "__main__":
    run_main(main)

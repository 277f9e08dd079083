"""Stage train_world_model: an RSSM on play data → data/world_model.pt, data/metrics/world_model.json.

Resume: every `world_model.checkpoint_every` steps the trainer state goes to
data/checkpoints/world_model.pt (not a DVC output, so DVC does not delete it before a re-run);
a re-run with the same params and play data continues from it, and the file is removed once
the model is written.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.atomic_files import remove_stale_temporaries
from diwa.config import load_stage_params, params_hash, resolve_device, section_hash
from diwa.errors import ConfigError
from diwa.data.hdf5 import EpisodeReader, file_digest
from diwa.data.sequences import SequenceSampler, split_episodes
from diwa.guards import CheckpointError, check_finite_params, find_nonfinite_tensor, read_checkpoint
from diwa.tracking import stage_run
from diwa.world_model.evaluate import filtering_errors, image_strip, open_loop_errors
from diwa.world_model.train import LR_HINT, WorldModelTrainer, build_world_model, fit_normalizers, model_checkpoint
from stages.common import parse_args, progress, repo_root, run_main, save_figure, save_torch, write_json


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "world_model", "tracking"], args.overrides)
    cfg, root = params.world_model, repo_root()
    missing = [k for k in cfg.obs_keys if k not in params.env.obs_keys]
    if missing:
        raise ConfigError(f"world_model.obs_keys: {', '.join(missing)} not recorded (env.obs_keys: "
                          f"{', '.join(params.env.obs_keys)})")
    device = resolve_device(params.device, params.matmul_precision)
    with EpisodeReader(root / paths.PLAY, kind="play", required_obs=cfg.obs_keys) as reader:
        episodes = list(reader)
    for ep in episodes:  # keep only the modalities the world model sees
        ep.obs = {k: ep.obs[k] for k in cfg.obs_keys}
    rng = np.random.default_rng(params.seed)
    torch.manual_seed(params.seed)
    train_ids, val_ids = split_episodes(len(episodes), cfg.val_fraction, rng)
    train_eps, val_eps = [episodes[i] for i in train_ids], [episodes[i] for i in val_ids]
    action_dim = episodes[0].actions.shape[1]
    model = build_world_model({k: v.shape[1:] for k, v in episodes[0].obs.items()}, action_dim, cfg)
    fit_normalizers(model, train_eps)
    trainer = WorldModelTrainer(model, cfg, device)
    train_sampler = SequenceSampler(train_eps, cfg.seq_len, rng, cfg.reset_prob)
    val_sampler = SequenceSampler(val_eps, cfg.seq_len, np.random.default_rng(params.seed + 1))
    phash = params_hash(params, ["env", "world_model"])
    # A checkpoint is reusable when everything but the logging cadence is the same.
    # not steps: the LR schedule spans them; evaluation settings do not change training
    cadence = {"val_every", "val_batches", "checkpoint_every", "eval_context", "eval_horizons", "eval_windows",
               "eval_samples"}
    resume_key = (f"{params.seed}:"
                  f"{section_hash(cfg, exclude=cadence)}:{file_digest(root / paths.PLAY)}")
    checkpoint = root / paths.WORLD_MODEL_RESUME
    remove_stale_temporaries(checkpoint)  # a run killed mid-save leaves <checkpoint>.tmp-<pid>
    state = _resume_state(checkpoint, device, trainer, resume_key) if checkpoint.exists() else None
    if state is not None:
        trainer.load_state_dict(state)
        rng.bit_generator.state = state["sampler_rng"]
        torch.set_rng_state(state["torch_rng"].cpu())  # map_location put it on `device`; the CPU RNG takes it back
        if device.type == "cuda" and "cuda_rng" in state:  # the RSSM's latent samples on a GPU draw from its RNG
            torch.cuda.set_rng_state(state["cuda_rng"].cpu(), device)
        print(f"resuming from {paths.WORLD_MODEL_RESUME} at step {trainer.step}")
    section = {"seed": params.seed, "device": params.device, "world_model": cfg.model_dump(),
               "recorded_obs_keys": list(params.env.obs_keys)}
    with stage_run("train_world_model", repo_root=root, cfg=params.tracking, params=section,
                   params_hash=phash) as run:
        start, start_step = time.perf_counter(), trainer.step
        with progress() as bar:
            task = bar.add_task("world model", total=cfg.steps, completed=trainer.step)
            while trainer.step < cfg.steps:
                terms = trainer.train_step(train_sampler.sample(cfg.batch))
                bar.advance(task)
                if trainer.step % params.tracking.log_every == 0:
                    run.log_metrics({f"train/{k}": v for k, v in terms.items()}, step=trainer.step)
                if trainer.step % cfg.val_every == 0:
                    val = trainer.validate(val_sampler, cfg.val_batches, cfg.batch)
                    run.log_metrics({f"val/{k}": v for k, v in val.items()}, step=trainer.step)
                if trainer.step % cfg.checkpoint_every == 0 and trainer.step < cfg.steps:
                    check_finite_params("world model", model, LR_HINT)
                    cuda_rng = {"cuda_rng": torch.cuda.get_rng_state(device)} if device.type == "cuda" else {}
                    save_torch({**trainer.state_dict(), "resume_key": resume_key,
                                "sampler_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                                **cuda_rng}, checkpoint)
        train_seconds = time.perf_counter() - start
        val = trainer.validate(val_sampler, cfg.val_batches, cfg.batch)
        open_loop = open_loop_errors(model, val_eps, context=cfg.eval_context, horizons=cfg.eval_horizons,
                                     windows=cfg.eval_windows, rng=np.random.default_rng(params.seed + 2),
                                     device=device, samples=cfg.eval_samples)
        filtering = filtering_errors(model, val_eps, device=device)
        check_finite_params("world model", model, LR_HINT)
        save_torch(model_checkpoint(model, cfg, action_dim, {"params_hash": phash}), root / paths.WORLD_MODEL)
        key = "scene" if "scene" in open_loop else next(iter(open_loop))
        metrics = {
            "val_loss": val["loss"], "val": val, "steps": cfg.steps, "train_episodes": len(train_eps),
            "val_episodes": len(val_eps),
            "sequence_steps_per_s": (trainer.step - start_step) * cfg.batch * cfg.seq_len / max(train_seconds, 1e-9),
            "open_loop": {"key": key, "horizons": list(cfg.eval_horizons), **open_loop[key],
                          "by_key": open_loop},
            "filtering": filtering,  # posterior reconstruction error, first frame vs later frames, per key
        }
        write_json(root / paths.metrics("world_model"), metrics)
        run.log_metrics({k: v for k, v in metrics.items() if k != "open_loop"})  # filtering flattens to filtering/<key>/...
        for i, h in enumerate(cfg.eval_horizons):
            run.log_metrics({f"open_loop/{name}": errs[i] for name, errs in open_loop[key].items()}, step=h)
        plot = root / paths.plot("world_model_open_loop")
        save_figure(_open_loop_plot(open_loop, cfg.eval_horizons), plot)
        run.log_artifact(plot)
        for key in model.image_keys:  # real (top) vs imagined (bottom) frames, for people to look at
            strip = image_strip(model, val_eps, key=key, context=cfg.eval_context, horizons=cfg.eval_horizons,
                                rng=np.random.default_rng(params.seed + 3), device=device)
            run.log_image(strip, f"open_loop_{key}.png")
        checkpoint.unlink(missing_ok=True)
        remove_stale_temporaries(checkpoint)


RESUME_KEYS = ("model", "optimizer", "scheduler", "step", "sampler_rng", "torch_rng")


def _resume_state(checkpoint: Path, device: Any, trainer: WorldModelTrainer, resume_key: str) -> dict | None:
    """The resume checkpoint's state when it was written for these params and data; None otherwise, after
    setting a damaged one aside as <name>.corrupt with a one-line warning."""
    try:
        state = read_checkpoint(checkpoint, map_location=device)
    except CheckpointError as err:
        return _set_aside(checkpoint, str(err).removeprefix(f"{checkpoint}: "))
    if state.get("resume_key") != resume_key:
        print(f"ignoring {paths.WORLD_MODEL_RESUME}: written for other params or data")
        return None
    missing = [k for k in RESUME_KEYS if k not in state]
    if missing:
        return _set_aside(checkpoint, f"not a resume checkpoint (no {', '.join(missing)})")
    weights, shapes = state["model"], {k: tuple(v.shape) for k, v in trainer.model.state_dict().items()}
    if not isinstance(weights, dict) or {k: tuple(getattr(v, "shape", ())) for k, v in weights.items()} != shapes:
        return _set_aside(checkpoint, "weights that do not fit this model")
    found = find_nonfinite_tensor(weights)
    return _set_aside(checkpoint, f"non-finite weights ({found})") if found else state


def _set_aside(checkpoint: Path, problem: str) -> None:
    """Rename a damaged resume checkpoint to <name>.corrupt and say so on one line."""
    aside = checkpoint.with_name(checkpoint.name + ".corrupt")
    checkpoint.replace(aside)
    print(f"warning: {paths.WORLD_MODEL_RESUME}: {problem}; set aside as {aside.name}, training from step 0",
          file=sys.stderr)


def _open_loop_plot(open_loop: dict[str, dict[str, list[float]]], horizons: Sequence[int]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(open_loop), figsize=(4.5 * len(open_loop), 3.4), squeeze=False)
    for ax, (key, errs) in zip(axes[0], open_loop.items()):
        ax.plot(horizons, errs["model_error"], "o-", label="world model: mean of sampled futures")
        ax.plot(horizons, errs["sample_error"], "^-", alpha=0.7, label="world model: one sampled future")
        ax.plot(horizons, errs["mode_error"], "v:", alpha=0.7, label="world model: prior modes")
        ax.plot(horizons, errs["copy_last_error"], "s--", label="copy last observation")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("horizon (env steps)")
        ax.set_ylabel("MSE (per-dim std units)" if not key.startswith("rgb_") else "pixel MSE")
        ax.set_title(f"held-out play: {key}")
        ax.legend(fontsize=7, loc="lower right")
    return fig


if __name__ == "__main__":
    run_main(main)

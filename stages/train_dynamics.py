"""Stage train_dynamics: a dynamics MLP on play's vector state → data/dynamics.pt, data/metrics/dynamics.json.

It predicts every frame of a policy chunk (policy.execute actions) from the state before it. The
play episodes the world model holds out are held out here too; the metrics are their forecast
errors one to dynamics.eval_chunks chunks ahead (chained), beside copy-last, in units of each
dimension's play std. Fine-tuning uses it when imagination.dynamics is `state`. With dynamics.members > 1
it trains that many (member i at seed + i) and saves them as one DynamicsEnsemble; the forecast is
then the members' mean.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.data.sequences import split_episodes
from diwa.errors import ConfigError
from diwa.tracking import stage_run
from diwa.world_model.dynamics import (DynamicsEnsemble, dynamics_checkpoint, forecast_errors, stack_state, state_slices,
                           train_chunk_dynamics)
from stages.common import parse_args, progress, repo_root, run_main, save_figure, save_torch, write_json


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "world_model", "dynamics", "policy", "imagination", "tracking"],
                               args.overrides)
    cfg, root, chunk = params.dynamics, repo_root(), params.policy.execute
    missing = [k for k in cfg.keys if k not in params.env.obs_keys]
    if missing:
        raise ConfigError(f"dynamics.keys: {', '.join(missing)} not recorded (env.obs_keys: "
                          f"{', '.join(params.env.obs_keys)})")
    section = {"seed": params.seed, "device": params.device, "dynamics": cfg.model_dump(), "chunk": chunk}
    with stage_run("train_dynamics", repo_root=root, cfg=params.tracking, params=section,
                   params_hash=params_hash(params, ["dynamics"])) as run, progress() as bar:
        task = bar.add_task("dynamics", total=cfg.steps * cfg.members)

        def on_step(member: int, step: int, loss: float) -> None:
            bar.advance(task)
            if step % params.tracking.log_every == 0:
                run.log_metrics({"train/loss" if member == 0 else f"train/loss_member{member}": loss}, step=step)

        model, metrics = fit_dynamics(params, root, on_step)
        errors, seconds = metrics["forecast"], metrics["seconds"]
        save_torch(dynamics_checkpoint(model, cfg.keys), root / paths.DYNAMICS)
        write_json(root / paths.metrics("dynamics"), metrics)
        run.log_metrics({"seconds": seconds})
        for key, errs in errors.items():
            for c, (m, copy) in enumerate(zip(errs["model_error"], errs["copy_last_error"]), 1):
                run.log_metrics({f"forecast/{key}/model_error": m, f"forecast/{key}/copy_last_error": copy}, step=c)
        plot = root / paths.plot("dynamics_forecast")
        save_figure(_forecast_plot(errors, chunk), plot)
        run.log_artifact(plot)
    print(f"dynamics: {seconds:.0f} s; held-out scene MSE 1 / {cfg.eval_chunks} chunks ahead "
          + ", ".join(f"{k} {e['model_error'][0]:.4f} / {e['model_error'][-1]:.4f} (copy-last "
                      f"{e['copy_last_error'][0]:.4f} / {e['copy_last_error'][-1]:.4f})" for k, e in errors.items()))


def fit_dynamics(params: Any, root: Path, on_step: Callable[[int, int, float], None] | None = None,
                 play: Sequence[Path] = ()) -> tuple[Any, dict[str, Any]]:
    """Train the dynamics params ask for on play's training episodes (the world model's split; `play`: other play
    files, their episodes appended and split with them): the model and its metrics (held-out forecast errors
    beside copy-last); `on_step(member, step, loss)` after every step."""
    cfg, chunk, device = params.dynamics, params.policy.execute, resolve_device(params.device, params.matmul_precision)
    episodes = []
    for path in [root / paths.PLAY, *play]:
        with EpisodeReader(path, kind="play", required_obs=cfg.keys) as reader:
            episodes += list(reader)
    train_ids, val_ids = split_episodes(len(episodes), params.world_model.val_fraction,
                                        np.random.default_rng(params.seed))  # the world model's split
    states = [stack_state(ep.obs, cfg.keys) for ep in episodes]  # (T, S) each
    actions = [ep.actions.astype(np.float32) for ep in episodes]
    key_slices = state_slices({k: episodes[0].obs[k].shape[-1] for k in cfg.keys}, cfg.keys)
    position = 0  # where the end effector's xyz starts in the state (read only with fourier_periods)
    if cfg.fourier_periods:
        if params.imagination.support_key not in key_slices:
            raise ConfigError(f"dynamics.fourier_periods encode imagination.support_key "
                              f"{params.imagination.support_key!r}, which dynamics.keys ({', '.join(cfg.keys)}) lack")
        position = key_slices[params.imagination.support_key].start
    start = time.perf_counter()
    members = [train_chunk_dynamics([states[i] for i in train_ids], [actions[i] for i in train_ids], chunk,
                                    steps=cfg.steps, batch=cfg.batch, lr=cfg.lr, hidden=cfg.hidden,
                                    layers=cfg.layers, seed=params.seed + m, periods=cfg.fourier_periods,
                                    position=position, device=device,
                                    on_step=None if on_step is None else lambda step, loss, m=m: on_step(m, step, loss))
               for m in range(cfg.members)]
    model = members[0] if cfg.members == 1 else DynamicsEnsemble(members)
    seconds = time.perf_counter() - start
    std = np.concatenate([states[i] for i in train_ids]).std(0).clip(1e-6)  # (S,) play std per dim
    errors = forecast_errors(model, [states[i] for i in val_ids], [actions[i] for i in val_ids], key_slices,
                             std, cfg.eval_chunks)
    metrics = {"chunk": chunk, "steps": cfg.steps, "members": cfg.members, "seconds": seconds,
               "train_episodes": len(train_ids), "val_episodes": len(val_ids),
               "horizons_in_chunks": list(range(1, cfg.eval_chunks + 1)), "forecast": errors}
    return model, metrics


def _forecast_plot(errors: dict[str, dict[str, list[float]]], chunk: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(errors), figsize=(4.5 * len(errors), 3.4), squeeze=False)
    for ax, (key, errs) in zip(axes[0], errors.items()):
        steps = [chunk * (c + 1) for c in range(len(errs["model_error"]))]
        ax.plot(steps, errs["model_error"], "o-", label="dynamics MLP (chained chunks)")
        ax.plot(steps, errs["copy_last_error"], "s--", label="copy last observation")
        ax.set_yscale("log")
        ax.set_xlabel("horizon (env steps)")
        ax.set_ylabel("MSE (per-dim play std units)")
        ax.set_title(f"held-out play: {key}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    run_main(main)

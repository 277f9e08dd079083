"""Stage pretrain_policy: behaviour cloning of one skill's encoded demos → data/policy/<skill>/seed<N>/base.pt.

The policy (diffusion with the backbone in policy.backbone, or the `gaussian` MSE baseline)
maps the last policy.obs_horizon world-model features to a chunk of policy.chunk actions.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.policy import ChunkPolicy, build_policy, make_chunks, policy_checkpoint, train_policy
from diwa.tracking import stage_run
from stages.common import (parse_args, progress, repo_root, run_main, save_figure, save_torch, seeded_params,
                           skill_argument, write_json)


def demo_chunks(root: Path, skill: str, cfg: Any) -> tuple[np.ndarray, np.ndarray, int]:
    """The skill's encoded demos as training samples: cond (N, To, D), action chunks (N, Ta, A), the demo count."""
    with EpisodeReader(root / paths.latents(skill), kind="latents", skill=skill, required_obs=["features"]) as reader:
        demos = list(reader)
    cond, actions = make_chunks([d.obs["features"] for d in demos], [d.actions for d in demos],
                                cfg.obs_horizon, cfg.chunk)
    return cond, actions, len(demos)


def pretrain(cfg: Any, cond: np.ndarray, actions: np.ndarray, *, seed: int, device: Any,
             on_epoch: Callable[[int, float], None] | None = None) -> tuple[ChunkPolicy, dict[str, Any]]:
    """Build the policy `cfg` asks for (initialised from `seed`) and behaviour-clone it on cond/actions."""
    policy = build_policy(cfg, cond.shape[2], actions.shape[2], seed=seed)
    return policy, train_policy(policy, cond, actions, cfg, seed=seed, device=device, on_epoch=on_epoch)


def _loss_plot(losses: list[float], skill: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(range(1, len(losses) + 1), losses)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    ax.set_title(f"behaviour cloning: {skill}")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill whose demos to clone", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["policy", "tracking"], args.overrides), args.seed)
    cfg, root, skill = params.policy, repo_root(), args.skill
    key = paths.run_key(skill, params.seed)
    device = resolve_device(params.device, params.matmul_precision)
    cond, actions, n_demos = demo_chunks(root, skill, cfg)  # (N, To, D), (N, Ta, A)
    cond_dim, action_dim = cond.shape[2], actions.shape[2]
    section = {"seed": params.seed, "device": params.device, "policy": cfg.model_dump()}
    with stage_run("pretrain_policy", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["policy"])) as run:
        with progress() as bar:
            task = bar.add_task(f"pretrain {skill}", total=cfg.epochs)

            def on_epoch(epoch: int, loss: float) -> None:
                bar.advance(task)
                run.log_metrics({"train/loss": loss}, step=epoch)

            policy, summary = pretrain(cfg, cond, actions, seed=params.seed, device=device, on_epoch=on_epoch)
        save_torch(policy_checkpoint(policy, cfg, cond_dim, action_dim),
                   root / paths.policy(skill, params.seed, "base"))
        metrics = {"final_loss": summary["final_loss"], "epochs": summary["epochs"], "steps": summary["steps"],
                   "samples": int(len(cond)), "demos": n_demos, "backbone": cfg.backbone,
                   "parameters": sum(p.numel() for p in policy.parameters())}
        write_json(root / paths.metrics("pretrain", key), metrics)
        run.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
        plot = root / paths.plot(f"pretrain/{key}")
        save_figure(_loss_plot(summary["losses"], skill), plot)
        run.log_artifact(plot)


if __name__ == "__main__":
    run_main(main)

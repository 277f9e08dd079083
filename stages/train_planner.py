"""Stage train_planner: one language-conditioned latent planner (LAD) for every skill → data/language/planner.pt.

Trained on the encoded demos of all skills together; each sample is paired with a random training
phrasing of its skill (the cached embeddings of embed_instructions; the held-out phrasings are
never seen here). The loss curve goes to data/plots/language/planner_loss.png.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.errors import DataError
from diwa.language.flat import fit_on_rows
from diwa.language.planner import LatentPlanner
from diwa.language.train import InstructionSampler, plan_windows, planner_checkpoint, train_planner
from diwa.tracking import stage_run
from stages.common import parse_args, progress, repo_root, run_main, save_figure, save_torch, write_json


class Instructions(NamedTuple):
    """The cached embeddings: tokens (M, L, E), mask (M, L), pooled (M, E) and, per skill, its phrasings' rows."""

    tokens: torch.Tensor
    mask: torch.Tensor
    pooled: np.ndarray
    rows: list[list[int]]


def load_instructions(root: Path, skills: Sequence[str], split: str) -> Instructions:
    """embed_instructions' table, with the rows of each skill's phrasings in `split` (a DataError if any has none)."""
    path = root / paths.INSTRUCTIONS
    if not path.exists():
        raise DataError(f"{paths.INSTRUCTIONS} is missing: run `dvc repro embed_instructions`")
    with np.load(path) as table:
        tokens, mask, pooled, skill, kind = (table[k] for k in ("tokens", "mask", "pooled", "skill", "split"))
    rows = [np.flatnonzero((skill == s) & (kind == split)).tolist() for s in skills]
    missing = [s for s, r in zip(skills, rows) if not r]
    if missing:
        raise DataError(f"{paths.INSTRUCTIONS} has no {split} phrasings of {missing}: re-run embed_instructions")
    return Instructions(torch.as_tensor(tokens), torch.as_tensor(mask), pooled, rows)


def _loss_plot(losses: list[float]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(range(1, len(losses) + 1), losses)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("denoising loss")
    ax.set_title("language planner (all skills)")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["demos", "language", "tracking"], args.overrides)
    cfg, root = params.language, repo_root()
    skills = cfg.skills or params.demos.skills
    device = resolve_device(params.device, params.matmul_precision)
    episodes = []
    for i, skill in enumerate(skills):
        with EpisodeReader(root / paths.latents(skill), kind="latents", skill=skill,
                           required_obs=["features"]) as reader:
            episodes += [(i, d.obs["features"], d.actions) for d in reader]
    windows = plan_windows(episodes, cfg.horizon)
    tokens, mask, pooled, rows = load_instructions(root, skills, "train")
    projection = None
    if cfg.instruction == "projected":  # one token: the pooled embedding through the baselines' LDA projection
        projection = fit_on_rows(pooled, rows)
        tokens = torch.as_tensor(projection(pooled))[:, None]  # (M, 1, S-1)
        mask = torch.ones(len(tokens), 1, dtype=torch.bool)  # (M, 1)
    torch.manual_seed(params.seed)
    planner = LatentPlanner(cfg, windows.state.shape[1], windows.actions.shape[2], tokens.shape[2])
    section = {"seed": params.seed, "device": params.device, "language": cfg.model_dump()}
    with stage_run("train_planner", repo_root=root, cfg=params.tracking, params=section, seed=params.seed,
                   params_hash=params_hash(params, ["language"])) as run:
        with progress() as bar:
            task = bar.add_task("train planner", total=cfg.epochs)

            def on_epoch(epoch: int, loss: float) -> None:
                bar.advance(task)
                run.log_metrics({"train/loss": loss}, step=epoch)

            sampler = InstructionSampler(tokens.to(device), mask.to(device), rows,
                                         noise=cfg.text_noise.planner if projection is not None else 0.0)
            summary = train_planner(planner, windows, sampler, cfg, seed=params.seed, device=device,
                                    on_epoch=on_epoch)
        save_torch(planner_checkpoint(planner, skills, None if projection is None else projection.state()), root / paths.PLANNER)
        metrics = {"final_loss": summary["final_loss"], "epochs": summary["epochs"], "steps": summary["steps"],
                   "windows": int(len(windows.state)), "demos": len(episodes), "skills": len(skills),
                   "parameters": sum(p.numel() for p in planner.parameters())}
        write_json(root / paths.metrics("language/planner"), metrics)
        run.log_metrics(metrics)
        plot = root / paths.plot("language/planner_loss")
        save_figure(_loss_plot(summary["losses"]), plot)
        run.log_artifact(plot)


if __name__ == "__main__":
    run_main(main)

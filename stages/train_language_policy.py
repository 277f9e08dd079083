"""Stage train_language_policy: the plan-free language baseline → data/language/policy.pt.

The per-skill policy's network (the `policy` section: backbone, chunk, horizons) trained once on
every skill's encoded demos, its condition the features and the projected pooled embedding of a
training phrasing of the demo's skill (each sample draws one phrasing, fixed for the run; the
projection is fit on the training phrasings and saved in the checkpoint). LAD compares its planner
with such a policy; so does evaluate_language. With --gaussian the same network regresses the chunk
with a Gaussian (MSE) head instead of diffusing it, MCIL-like → data/language/gaussian.pt.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.language.flat import fit_on_rows, with_instruction
from diwa.policy import build_policy, make_chunks, policy_checkpoint, train_policy
from diwa.tracking import stage_run
from stages.common import parse_args, progress, repo_root, run_main, save_torch, write_json
from stages.train_planner import load_instructions


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, lambda p: p.add_argument(
        "--gaussian", action="store_true", help="a Gaussian (MSE) head instead of diffusion (the MCIL-like baseline)"))
    params = load_stage_params(args.params, ["demos", "policy", "language", "tracking"], args.overrides)
    root, lang = repo_root(), params.language
    name, out = ("gaussian", paths.LANGUAGE_GAUSSIAN) if args.gaussian else ("policy", paths.LANGUAGE_POLICY)
    cfg = params.policy.model_copy(update={"epochs": lang.baseline_epochs,
                                           "ema_start_epoch": min(params.policy.ema_start_epoch,
                                                                  lang.baseline_epochs - 1),
                                           **({"backbone": "gaussian"} if args.gaussian else {})})
    skills = lang.skills or params.demos.skills
    device = resolve_device(params.device, params.matmul_precision)
    table = load_instructions(root, skills, "train")
    rng = np.random.default_rng(params.seed)
    noise = lang.text_noise.gaussian if args.gaussian else lang.text_noise.policy
    projection = fit_on_rows(table.pooled, table.rows)
    embedded = projection(table.pooled)  # (M, S-1)
    conds, acts = [], []
    for i, skill in enumerate(skills):
        with EpisodeReader(root / paths.latents(skill), kind="latents", skill=skill,
                           required_obs=["features"]) as reader:
            demos = list(reader)
        cond, actions = make_chunks([d.obs["features"] for d in demos], [d.actions for d in demos],
                                    cfg.obs_horizon, cfg.chunk)  # (N, To, D), (N, Ta, A)
        rows = rng.choice(table.rows[i], size=len(cond))
        embedding = embedded[rows]  # (N, S-1)
        if noise > 0:  # one noisy copy per sample, fixed for the run (the dataset is static)
            embedding = embedding + noise * rng.standard_normal(embedding.shape).astype(np.float32)
        conds.append(with_instruction(cond, embedding))  # (N, To, D + S-1)
        acts.append(actions)
    cond, actions = np.concatenate(conds), np.concatenate(acts)
    policy = build_policy(cfg, cond.shape[2], actions.shape[2], seed=params.seed)
    section = {"seed": params.seed, "device": params.device, "policy": cfg.model_dump(), "skills": skills}
    with stage_run(f"train_language_{name}", repo_root=root, cfg=params.tracking, params=section, seed=params.seed,
                   params_hash=params_hash(params, ["policy", "language"])) as run:
        with progress() as bar:
            task = bar.add_task(f"train language {name}", total=cfg.epochs)

            def on_epoch(epoch: int, loss: float) -> None:
                bar.advance(task)
                run.log_metrics({"train/loss": loss}, step=epoch)

            summary = train_policy(policy, cond, actions, cfg, seed=params.seed, device=device, on_epoch=on_epoch)
        checkpoint = policy_checkpoint(policy, cfg, cond.shape[2], actions.shape[2])
        checkpoint["skills"] = list(skills)
        checkpoint["instruction_projection"] = projection.state()
        save_torch(checkpoint, root / out)
        metrics = {"final_loss": summary["final_loss"], "epochs": summary["epochs"], "steps": summary["steps"],
                   "samples": int(len(cond)), "skills": len(skills), "backbone": cfg.backbone}
        write_json(root / paths.metrics(f"language/{name}"), metrics)
        run.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})


if __name__ == "__main__":
    run_main(main)

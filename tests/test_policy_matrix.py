"""The pretrain_policy stage's training helpers, and bench/probes/policy_matrix's configurations, table and plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from bench.probes.policy_matrix import (configurations, plot_mode_shares, plot_success_vs_ddim, sampler_steps,
                                        summary_markdown)
from diwa import paths
from diwa.config import PolicyConfig
from diwa.data import Episode, EpisodeWriter
from diwa.policy import build_policy, train_policy
from stages.pretrain_policy import demo_chunks, pretrain


def _latents(root: Path, skill: str) -> None:
    rng = np.random.default_rng(0)
    path = root / paths.latents(skill)
    path.parent.mkdir(parents=True)
    with EpisodeWriter(path, kind="latents", env_name="playtable", skill=skill) as w:
        for length in (5, 7):
            w.add(Episode(obs={"features": rng.normal(size=(length, 6)).astype(np.float32)},
                          actions=rng.uniform(-1, 1, size=(length, 7)).astype(np.float32),
                          states=np.zeros((length, 3))))


def test_pretrain_helpers_chunk_the_demos_and_train_as_the_stage_did(tmp_path: Path) -> None:
    _latents(tmp_path, "turn_on_led")
    cfg = PolicyConfig(backbone="mlp", hidden=[16, 16], denoising_steps=3, obs_horizon=2, chunk=3, execute=2,
                       time_dim=8, epochs=2, batch=4, ema_start_epoch=0)
    cond, actions, demos = demo_chunks(tmp_path, "turn_on_led", cfg)
    assert (cond.shape, actions.shape, demos) == ((12, 2, 6), (12, 3, 7), 2)
    policy, summary = pretrain(cfg, cond, actions, seed=3, device="cpu")
    reference = build_policy(cfg, 6, 7, seed=3)  # what the stage's main did before the helpers
    train_policy(reference, cond, actions, cfg, seed=3)
    assert summary["epochs"] == 2 and len(summary["losses"]) == 2
    for (name, a), b in zip(policy.state_dict().items(), reference.state_dict().values()):
        assert torch.equal(a, b), name


def _cell(config: str, backbone: str, sampler: str, skill: str, rate: float) -> dict:
    modes = {"modes": ["a", "b"], "rollout_share": {"b": 0.25, "a": 0.5}, "between": 0.25,  # keys sorted as stored
             "rollouts": 4}
    return {"config": config, "backbone": backbone, "horizons": [1, 4, 4], "sampler": sampler, "skill": skill,
            "success_rate": rate, "ci_low": rate / 2, "ci_high": min(1.0, rate * 1.5),
            "latency_ms": {"1": 1.0, "10": 2.0}, "modes": modes, "train": {"train_s": None if backbone == "mlp"
                                                                            else 12.0}}


def test_matrix_configurations_table_and_plots(tmp_path: Path) -> None:
    configs = configurations(["mlp", "gaussian"], [2, 5], "unet1d", (1, 4, 4), (2, 16, 8))
    assert [(c.name, c.horizons, c.samplers) for c in configs] == [
        ("mlp", (1, 4, 4), ("ddpm", "ddim2", "ddim5")), ("gaussian", (1, 4, 4), ("mse",)),
        ("unet1d_dp", (2, 16, 8), ("ddpm",))]
    assert [sampler_steps(s) for s in ("ddpm", "ddim5", "mse")] == [None, 5, None]
    skills = ["s1", "s2"]
    cells = [_cell("mlp", "mlp", sampler, skill, 0.8) for sampler in ("ddpm", "ddim2", "ddim5") for skill in skills]
    cells += [_cell("gaussian", "gaussian", "mse", "s1", 0.4)]
    demos = {s: {"modes": ["a", "b"], "demo_share": {"a": 0.6, "b": 0.4}, "labelled": 10} for s in skills}
    data = {"command": "python -m bench.probes.policy_matrix", "wall_s": 60.0, "torch_threads": 1, "seed": 0,
            "epochs": 2, "episodes": 5, "start_seeds": [1000, 1004], "denoising_steps": 20, "skills": skills,
            "demos": demos, "cells": cells,
            "failures": [{"config": "unet1d_dp", "skill": "s1", "stage": "pretrain", "error": "ValueError: x",
                          "where": ["a.py:1 in f"]}]}
    table = summary_markdown(data).splitlines()
    rows = [line for line in table if line.startswith("| ")]
    assert len(rows) == 1 + 1 + 4  # header, demos, three mlp samplers, gaussian
    assert rows[2].startswith("| mlp (1, 4, 4) · DDPM 20 | 0.80 [0.40, 1.00] | 0.80 [0.40, 1.00] | 0.80 |")
    assert "0.50/0.25/0.25" in rows[2] and rows[2].endswith("| 1.0 / 2.0 | reused |")
    assert rows[5].startswith("| gaussian (1, 4, 4) · MSE | 0.40 [0.20, 0.60] | — | 0.40 (1 skills) |")
    assert table[-1] == "- unet1d_dp  s1 (pretrain): ValueError: x at a.py:1 in f"
    plot_success_vs_ddim(data, tmp_path / "a.png")
    plot_mode_shares(data, tmp_path / "b.png")
    assert (tmp_path / "a.png").stat().st_size > 0 and (tmp_path / "b.png").stat().st_size > 0

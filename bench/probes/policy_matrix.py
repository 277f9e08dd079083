"""Probe: Diffusion Policy's claims on our table: backbones, samplers and horizons, measured in the real simulator.

    python -m bench.probes.policy_matrix [--skills close_drawer move_slider_right turn_on_led]
        [--backbones mlp unet1d transformer gaussian] [--ddim 2 5 10] [--dp-backbone unet1d] [--dp-horizon 2 16 8]
        [--epochs N] [--episodes N] [--seed N] [--store data/policy_matrix] [--out docs/results/policy-matrix]
        [--retrain-mlp] [--latency-repeats 10] [--threads 1] [--params params.yaml]

For every skill and configuration it pretrains a policy with the pretrain_policy stage's own code
(stages.pretrain_policy.demo_chunks / pretrain, the `policy` params with the backbone and horizons
changed) into `--store` under the data root (DVC_ROOT), and evaluates it as the evaluate stage does
(diwa.evaluation.evaluate_from_starts, torch seeded by the policy seed, no imagination) on the
evaluation starts evaluate.start_seed + i, i < `--episodes`. Configurations:

- each `--backbones` entry at the params' horizons (To, Tp, Ta); the mlp one reuses
  data/policy/<skill>/seed<N>/base.pt when its config and dimensions equal the ones asked for (not timed then;
  `--retrain-mlp` retrains it);
- every diffusion backbone also sampled, without retraining, by DDIM at each `--ddim` step count besides DDPM over
  all K steps (policy.ddim_steps set in the checkpoint's config);
- `--dp-backbone` (none: skip) at Diffusion Policy's horizons `--dp-horizon` To Tp Ta, sampled by DDPM.

Per skill and configuration it records: real success with its 95% Wilson interval, the training wall time, the
sampling latency (median ms of one `act` call on real demo features, at batch 1 and at evaluate.num_envs, the
batch the rollouts sample at) and the strategy shares of the successful episodes (diwa.evaluation.modes) beside
the demos' (labels recovered by replay as bench/probes/modes.py does when the demos predate recorded strategies).
Cells already measured with the same settings are read back from `--store`, so an interrupted run resumes.
Writes matrix.json, summary.md, success_vs_ddim.png and mode_shares.png to `--out` after every cell. These are
measurements on the evaluation starts (issue 24 item 2); nothing is tuned on them. Not a test.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from bench.policy import median_ms
from diwa import paths
from diwa.config import load_stage_params, resolve_device
from diwa.evaluation import evaluate_from_starts
from diwa.evaluation.modes import BETWEEN, RULES, mode_coverage, recogniser_accuracy, rollout_modes
from diwa.policy import load_policy, policy_checkpoint
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, save_torch, skill_spec, write_json, write_text
from stages.pretrain_policy import demo_chunks, pretrain

REPO = Path(__file__).resolve().parents[2]
SKILLS = ["close_drawer", "move_slider_right", "turn_on_led"]


@dataclass(frozen=True)
class Config:
    """One trained policy: its name, backbone and horizons (To, Tp, Ta), and the samplers it is evaluated with."""

    name: str
    backbone: str
    horizons: tuple[int, int, int]
    samplers: tuple[str, ...]  # "ddpm", "ddim<n>", or "mse" (the gaussian baseline's mean)


def sampler_steps(sampler: str) -> int | None:
    """policy.ddim_steps for a sampler name: None for ddpm (and mse), n for ddim<n>."""
    return int(sampler[4:]) if sampler.startswith("ddim") else None


def sampler_label(sampler: str, denoising_steps: int) -> str:
    """How a sampler is printed: 'DDPM 20', 'DDIM 5', 'MSE'."""
    return {"ddpm": f"DDPM {denoising_steps}", "mse": "MSE"}.get(sampler, f"DDIM {sampler[4:]}")


def configurations(backbones: list[str], ddim: list[int], dp_backbone: str,
                   base: tuple[int, int, int], dp: tuple[int, int, int]) -> list[Config]:
    """The matrix's configurations: each backbone at `base` horizons (diffusion ones with DDPM and every DDIM
    count), then `dp_backbone` (unless 'none') at the `dp` horizons with DDPM."""
    samplers = ("ddpm", *(f"ddim{n}" for n in ddim))
    out = [Config(b, b, base, ("mse",) if b == "gaussian" else samplers) for b in backbones]
    if dp_backbone != "none":
        out.append(Config(f"{dp_backbone}_dp", dp_backbone, dp, ("mse",) if dp_backbone == "gaussian" else ("ddpm",)))
    return out


def failure(stage: str, err: BaseException) -> dict[str, Any]:
    """Where an exception was raised (the innermost frames in this repo) and its message."""
    frames = [f for f in traceback.extract_tb(err.__traceback__) if str(REPO) in f.filename or "/diwa/" in f.filename]
    where = [f"{Path(f.filename).relative_to(REPO) if str(REPO) in f.filename else f.filename}:{f.lineno} in {f.name}"
             for f in frames[-3:]]
    return {"stage": stage, "error": f"{type(err).__name__}: {err}", "where": where}


def read_record(path: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """A cached cell record when it was measured with exactly `settings`, else None."""
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    return record if record.get("settings") == settings else None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The probe's flags."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="+", default=SKILLS)
    parser.add_argument("--backbones", nargs="*", default=["mlp", "unet1d", "transformer", "gaussian"],
                        choices=["mlp", "unet1d", "transformer", "gaussian"])
    parser.add_argument("--ddim", nargs="*", type=int, default=[2, 5, 10], help="DDIM step counts")
    parser.add_argument("--dp-backbone", default="unet1d", help="backbone at Diffusion Policy's horizons (none: skip)")
    parser.add_argument("--dp-horizon", nargs=3, type=int, default=[2, 16, 8], metavar=("TO", "TP", "TA"))
    parser.add_argument("--epochs", type=int, default=None, help="default: policy.epochs")
    parser.add_argument("--episodes", type=int, default=None, help="default: evaluate.episodes")
    parser.add_argument("--seed", type=int, default=None, help="policy seed (default: the first of params seeds)")
    parser.add_argument("--store", default="data/policy_matrix", help="checkpoints and cell records, under the root")
    parser.add_argument("--out", default=str(REPO / "docs/results/policy-matrix"))
    parser.add_argument("--retrain-mlp", action="store_true", help="do not reuse data/policy/<skill>/seed<N>/base.pt")
    parser.add_argument("--latency-repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--retime", type=int, default=0, metavar="ROUNDS",
                        help="at the end, time every measured cell's act again, all cells in turn for ROUNDS rounds "
                             "(the median over rounds: one machine load for all rows)")
    parser.add_argument("--report-only", action="store_true",
                        help="train and evaluate nothing: rebuild the outputs from the cells stored under --store "
                             "(the others are listed as not measured)")
    return parser.parse_args(argv)


class NotMeasured(Exception):
    """A cell --report-only finds no stored record of."""


class Matrix:
    """The run's state: params, the world model's featurizer, per-skill envs and demo modes, the measured cells."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.params = load_stage_params(args.params, ["env", "demos", "policy", "evaluate"])
        self.root = repo_root()
        self.seed = self.params.seeds[0] if args.seed is None else args.seed
        self.params = self.params.model_copy(update={"seed": self.seed})
        self.policy_cfg = self.params.policy.model_copy(
            update={"epochs": args.epochs or self.params.policy.epochs, "ddim_steps": None})
        self.eval_cfg = self.params.evaluate.model_copy(update={
            "episodes": args.episodes or self.params.evaluate.episodes, "imagined_repeats": 0, "render_episodes": 0})
        self.device = resolve_device(self.params.device, self.params.matmul_precision)
        model, _ = load_world_model(str(self.root / paths.WORLD_MODEL), self.device, made_by="train_world_model")
        self.featurizer = Featurizer(model, self.device)
        self.env_cfg = self.params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
        self.store = self.root / args.store
        self.cells: list[dict[str, Any]] = []
        self.failures: list[dict[str, Any]] = []
        self.missing: list[dict[str, Any]] = []
        self.command = "python -m bench.probes.policy_matrix " + " ".join(sys.argv[1:])
        self.commands: list[str | None] = []  # the command that measured each cell (None: not recorded)
        self.stamps: list[float] = []  # when each cell's record was written (unix time)
        self.timed: list[tuple[dict[str, Any], str, np.ndarray]] = []  # per cell: checkpoint, sampler, demo features
        self.demos: dict[str, dict[str, Any]] = {}
        self.start = time.perf_counter()

    def demo_modes(self, skill: str, spec: Any) -> tuple[list[str | None], float | None]:
        """The demos' strategies (recorded or recovered by replay, cached in the store) and the recogniser's accuracy."""
        from bench.probes.modes import demo_labels

        path = self.store / "demo_modes" / f"{skill}.json"
        settings = {"demos": str(self.root / paths.demos(skill)), "seed": self.seed}
        record = read_record(path, settings)
        if record is None:
            env = make_env(spec, self.params.env.model_copy(update={"obs_keys": ["proprio", "scene"]}), skill=skill)
            labels, obs = demo_labels(self.root, self.params, spec, env, skill)
            known = [i for i, y in enumerate(labels) if y is not None]
            accuracy = recogniser_accuracy(skill, [obs[i] for i in known], [labels[i] for i in known])
            record = {"settings": settings, "labels": labels, "accuracy": accuracy}
            write_json(path, record)
        coverage = mode_coverage(RULES[skill].modes, [], record["labels"], record["accuracy"])
        self.demos[skill] = {"modes": coverage["modes"], "demo_share": coverage["demo_share"],
                             "labelled": coverage["demos_labelled"], "demos": len(record["labels"]),
                             "accuracy": record["accuracy"]}
        return record["labels"], record["accuracy"]

    def trained(self, config: Config, skill: str) -> tuple[dict[str, Any], dict[str, Any], np.ndarray]:
        """The config's checkpoint for `skill` (reused, read back or trained now), its training record, and demo
        features (N, To, D) to time sampling on."""
        to, tp, ta = config.horizons
        cfg = self.policy_cfg.model_copy(update={"backbone": config.backbone, "obs_horizon": to, "chunk": tp,
                                                 "execute": ta})
        cond, actions, n_demos = demo_chunks(self.root, skill, cfg)
        folder = self.store / config.name / skill / f"seed{self.seed}"
        settings = {"policy": cfg.model_dump(mode="json"), "seed": self.seed, "cond_dim": int(cond.shape[2])}
        base = self.root / paths.policy(skill, self.seed, "base")
        if config.backbone == "mlp" and config.horizons == self._base_horizons() and not self.args.retrain_mlp \
                and base.exists():
            ckpt = torch.load(base, map_location="cpu", weights_only=True)
            if ckpt["config"] == settings["policy"] and ckpt["cond_dim"] == settings["cond_dim"]:
                return ckpt, {"reused": str(base.relative_to(self.root)), "train_s": None, "samples": len(cond),
                              "demos": n_demos}, cond
            print(f"  {base}: config differs from the one asked for; retraining", flush=True)
        record = read_record(folder / "train.json", settings)
        if record is not None and (folder / "base.pt").exists():
            return torch.load(folder / "base.pt", map_location="cpu", weights_only=True), record["train"], cond
        if self.args.report_only:
            raise NotMeasured
        start = time.perf_counter()
        policy, summary = pretrain(cfg, cond, actions, seed=self.seed, device=self.device)
        train_s = time.perf_counter() - start
        ckpt = policy_checkpoint(policy, cfg, cond.shape[2], actions.shape[2])
        save_torch(ckpt, folder / "base.pt")
        train = {"reused": None, "train_s": train_s, "final_loss": summary["final_loss"], "epochs": summary["epochs"],
                 "steps": summary["steps"], "samples": len(cond), "demos": n_demos,
                 "parameters": sum(p.numel() for p in policy.parameters())}
        write_json(folder / "train.json", {"settings": settings, "train": train})
        return ckpt, train, cond

    def _base_horizons(self) -> tuple[int, int, int]:
        p = self.params.policy
        return p.obs_horizon, p.chunk, p.execute

    def evaluate(self, config: Config, skill: str, sampler: str, ckpt: dict[str, Any], cond: np.ndarray,
                 envs: list[Any], labels: list[str | None], accuracy: float | None) -> dict[str, Any]:
        """One cell: the checkpoint sampled by `sampler`, in the real simulator and timed."""
        folder = self.store / config.name / skill / f"seed{self.seed}"
        settings = {"policy": ckpt["config"], "sampler": sampler, "evaluate": self.eval_cfg.model_dump(mode="json"),
                    "seed": self.seed, "latency_repeats": self.args.latency_repeats}
        record = read_record(folder / f"eval_{sampler}.json", settings)
        if record is not None:
            self.stamps.append((folder / f"eval_{sampler}.json").stat().st_mtime)
            self.commands.append(record.get("command"))
            return record["cell"]
        if self.args.report_only:
            raise NotMeasured
        config_dict = {**ckpt["config"], "ddim_steps": sampler_steps(sampler)}
        policy = load_policy({**ckpt, "config": config_dict}, self.device)
        batch = min(self.eval_cfg.num_envs, self.eval_cfg.episodes)
        torch.manual_seed(self.seed)
        latency = {str(b): median_ms(lambda b=b: policy.act(cond[:b]), self.args.latency_repeats)
                   for b in sorted({1, batch})}
        start = time.perf_counter()
        result = evaluate_from_starts(envs, policy, self.featurizer, skill=skill, cfg=self.eval_cfg, seed=self.seed)
        eval_s = time.perf_counter() - start
        modes = mode_coverage(RULES[skill].modes, rollout_modes(skill, result.observations, result.successes),
                              labels, accuracy)
        cell = {**result.summary(), "eval_s": eval_s, "latency_ms": latency, "modes": modes,
                "per_episode_success": [bool(s) for s in result.successes]}
        write_json(folder / f"eval_{sampler}.json", {"settings": settings, "cell": cell, "command": self.command})
        self.stamps.append(time.time())
        self.commands.append(self.command)
        return cell

    def run(self) -> None:
        """Every configuration over every skill, the outputs rewritten after each cell."""
        configs = configurations(self.args.backbones, self.args.ddim, self.args.dp_backbone, self._base_horizons(),
                                 tuple(self.args.dp_horizon))
        skills = self.args.skills
        specs = {s: skill_spec(self.params.env.name, s) for s in skills}
        modes = {s: self.demo_modes(s, specs[s]) for s in skills}
        for s in skills:
            shares = " / ".join(f"{m} {v:.2f}" if v is not None else f"{m} —"
                                for m, v in self.demos[s]["demo_share"].items())
            print(f"demos {s}: {shares} ({self.demos[s]['labelled']} of {self.demos[s]['demos']} labelled, "
                  f"recogniser accuracy {self.demos[s]['accuracy']})", flush=True)
        envs = {s: [make_env(specs[s], self.env_cfg, skill=s) for _ in range(min(self.eval_cfg.num_envs,
                                                                                  self.eval_cfg.episodes))]
                for s in skills}
        for config in configs:
            for skill in skills:
                try:
                    ckpt, train, cond = self.trained(config, skill)
                except NotMeasured:
                    self.missing += [{"config": config.name, "skill": skill, "sampler": s} for s in config.samplers]
                    continue
                except Exception as err:  # noqa: BLE001 - a failing configuration is a result, the matrix goes on
                    self.failures.append({"config": config.name, "skill": skill, **failure("pretrain", err)})
                    print(f"FAILED pretrain {config.name} {skill}: {self.failures[-1]}", flush=True)
                    self.write()
                    continue
                for sampler in config.samplers:
                    try:
                        cell = self.evaluate(config, skill, sampler, ckpt, cond, envs[skill], *modes[skill])
                    except NotMeasured:
                        self.missing.append({"config": config.name, "skill": skill, "sampler": sampler})
                        continue
                    except Exception as err:  # noqa: BLE001
                        self.failures.append({"config": config.name, "skill": skill, "sampler": sampler,
                                              **failure("evaluate", err)})
                        print(f"FAILED evaluate {config.name} {sampler} {skill}: {self.failures[-1]}", flush=True)
                        self.write()
                        continue
                    self.cells.append({"config": config.name, "backbone": config.backbone,
                                       "horizons": list(config.horizons), "sampler": sampler, "skill": skill,
                                       "train": train, **cell})
                    self.timed.append((ckpt, sampler, cond))
                    shares = "/".join("—" if v is None else f"{v:.2f}"
                                      for v in ordered_shares(cell["modes"]))
                    train_s = "reused" if train["train_s"] is None else f"{train['train_s']:.0f}s"
                    print(f"{config.name:12s} {sampler:6s} {skill:18s} success {cell['success_rate']:.2f} "
                          f"[{cell['ci_low']:.2f}, {cell['ci_high']:.2f}]  modes {shares}  latency "
                          f"{' '.join(f'b{b} {v:.1f}ms' for b, v in cell['latency_ms'].items())}  train {train_s}  "
                          f"eval {cell['eval_s']:.0f}s  (t {time.perf_counter() - self.start:.0f}s)", flush=True)
                    self.write()

    def retime(self, rounds: int) -> None:
        """Time every measured cell's `act` again, the cells in turn, `rounds` times; the median over rounds goes to
        each cell's latency_ms_retimed (the per-cell latency_ms was taken whenever its cell ran)."""
        policies = [load_policy({**ckpt, "config": {**ckpt["config"], "ddim_steps": sampler_steps(sampler)}},
                                self.device) for ckpt, sampler, _ in self.timed]
        batches = sorted({1, min(self.eval_cfg.num_envs, self.eval_cfg.episodes)})
        times: list[dict[int, list[float]]] = [{b: [] for b in batches} for _ in policies]
        torch.manual_seed(self.seed)
        for r in range(rounds):
            for i, (policy, (_, _, cond)) in enumerate(zip(policies, self.timed)):
                for b in batches:
                    times[i][b].append(median_ms(lambda: policy.act(cond[:b]), self.args.latency_repeats))
            print(f"retimed round {r + 1}/{rounds} ({time.perf_counter() - self.start:.0f}s)", flush=True)
        for cell, t in zip(self.cells, times):
            cell["latency_ms_retimed"] = {str(b): statistics.median(v) for b, v in t.items()}

    def write(self) -> None:
        """matrix.json, summary.md and the two plots, from the cells measured so far."""
        out = Path(self.args.out)
        data = {"command": self.command, "wall_s": time.perf_counter() - self.start,
                "measured_by": sorted({c for c in self.commands if c is not None}),
                "cells_span_s": max(self.stamps) - min(self.stamps) if self.stamps else None, "torch_threads": torch.get_num_threads(),
                "seed": self.seed, "epochs": self.policy_cfg.epochs, "episodes": self.eval_cfg.episodes,
                "start_seeds": [self.eval_cfg.start_seed, self.eval_cfg.start_seed + self.eval_cfg.episodes - 1],
                "denoising_steps": self.policy_cfg.denoising_steps, "skills": self.args.skills, "demos": self.demos,
                "cells": self.cells, "failures": self.failures, "not_measured": self.missing}
        write_json(out / "matrix.json", data)
        write_text(out / "summary.md", summary_markdown(data))
        plot_success_vs_ddim(data, out / "success_vs_ddim.png")
        plot_mode_shares(data, out / "mode_shares.png")


def rows(data: dict[str, Any]) -> list[tuple[str, str, dict[str, dict[str, Any]]]]:
    """(config, sampler, skill -> cell) in the order measured, one per configuration and sampler."""
    out: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for cell in data["cells"]:
        out.setdefault((cell["config"], cell["sampler"]), {})[cell["skill"]] = cell
    return [(c, s, cells) for (c, s), cells in out.items()]


def row_name(cell: dict[str, Any], sampler: str, k: int) -> str:
    """A configuration's name in the table: backbone, horizons (To, Tp, Ta), sampler."""
    return f"{cell['backbone']} ({', '.join(map(str, cell['horizons']))}) · {sampler_label(sampler, k)}"


def ordered_shares(modes: dict[str, Any]) -> list[float | None]:
    """A mode_coverage block's rollout shares in its `modes` order (stored JSON sorts the keys), then BETWEEN's."""
    return [*(modes["rollout_share"][m] for m in modes["modes"]), modes["between"]]


def _share(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def summary_markdown(data: dict[str, Any]) -> str:
    """The matrix as a markdown table: one row per configuration, success [95% CI] and mode shares per skill."""
    skills, k = data["skills"], data["denoising_steps"]
    batch = max((int(b) for c in data["cells"] for b in c["latency_ms"]), default=1)
    retimed = bool(data["cells"]) and all("latency_ms_retimed" in c for c in data["cells"])
    lines = [f"# Policy matrix: backbones, samplers, horizons ({data['episodes']} real episodes per cell, "
             f"starts {data['start_seeds'][0]}–{data['start_seeds'][1]}, {data['epochs']} epochs, seed {data['seed']})",
             "", f"Command: `{data['command']}` ({data['wall_s'] / 60:.0f} min, {data['torch_threads']} torch thread)"
             + ("; cells measured by " + ", ".join(f"`{c}`" for c in data.get("measured_by", [])) + f" over "
                f"{data['cells_span_s'] / 60:.0f} min (first to last cell written)"
                if data.get("cells_span_s") is not None and data.get("measured_by") else "") + ".",
             "", "Modes: share of the successful episodes per strategy, then the share the recogniser called between; "
             + "; ".join(f"{s}: {' / '.join(data['demos'][s]['modes'])}" for s in skills if s in data["demos"]) + ".",
             f"Latency: median ms of one `act` call (one chunk per batch element) at batch 1 and batch {batch} (the "
             "rollouts' batch), mean over skills"
             + (", timed again for every row in turn at the end (--retime), the median over rounds" if retimed else
                ", timed when each cell ran") + ". Train: wall seconds, mean over skills (DDIM rows sample the DDPM "
             "row's model).", ""]
    head = (["configuration"] + [f"{s} success [CI]" for s in skills] + ["mean"] + [f"{s} modes" for s in skills]
            + ["latency b1 / bN (ms)", "train (s)"])
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    demo = ["demos (labelled shares)"] + [""] * len(skills) + [""] + [
        "/".join(_share(data["demos"][s]["demo_share"][m]) for m in data["demos"][s]["modes"]) + " / —"
        if s in data["demos"] else ""
        for s in skills] + ["", ""]
    lines.append("| " + " | ".join(demo) + " |")
    for _, sampler, cells in rows(data):
        first = next(iter(cells.values()))
        rates = [cells[s]["success_rate"] for s in skills if s in cells]
        succ = [f"{cells[s]['success_rate']:.2f} [{cells[s]['ci_low']:.2f}, {cells[s]['ci_high']:.2f}]"
                if s in cells else "—" for s in skills]
        modes = ["/".join(_share(v) for v in ordered_shares(cells[s]["modes"])) if s in cells else "—" for s in skills]
        key = "latency_ms_retimed" if all("latency_ms_retimed" in c for c in cells.values()) else "latency_ms"
        lat = {b: np.mean([c[key][b] for c in cells.values()]) for b in first[key]}
        trains = [c["train"]["train_s"] for c in cells.values() if c["train"]["train_s"] is not None]
        train = f"{np.mean(trains):.0f}" if trains else "reused"
        if trains and len(trains) < len(cells):
            train += " (some reused)"
        mean = f"{np.mean(rates):.2f}" + ("" if len(rates) == len(skills) else f" ({len(rates)} skills)")
        lines.append("| " + " | ".join([row_name(first, sampler, k), *succ, mean, *modes,
                                         " / ".join(f"{v:.1f}" for v in lat.values()), train]) + " |")
    if data.get("not_measured"):
        lines += ["", "Not measured (out of time):", ""] + [f"- {m['config']} {m['sampler']} {m['skill']}"
                                                           for m in data["not_measured"]]
    if data["failures"]:
        lines += ["", "Failed:", ""] + [f"- {f['config']} {f.get('sampler', '')} {f['skill']} ({f['stage']}): "
                                        f"{f['error']} at {'; '.join(f['where'])}" for f in data["failures"]]
    return "\n".join(lines) + "\n"


def plot_success_vs_ddim(data: dict[str, Any], path: Path) -> None:
    """Success (mean over skills, and per skill with Wilson intervals) against DDIM steps per backbone; DDPM over
    all K steps at x = K, the gaussian baseline as a horizontal line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common import save_figure

    skills, k = data["skills"], data["denoising_steps"]
    base = [c for c in data["cells"] if c["config"] == c["backbone"]]  # the default horizons
    fig, axes = plt.subplots(1, len(skills) + 1, figsize=(3.6 * (len(skills) + 1), 3.4), sharey=True)
    for ax, skill in zip(axes, [*skills, None]):
        for i, backbone in enumerate(dict.fromkeys(c["backbone"] for c in base)):
            color = f"C{i}"
            pick = [c for c in base if c["backbone"] == backbone and (skill is None or c["skill"] == skill)]
            points: dict[int, list[dict[str, Any]]] = {}
            for c in pick:
                points.setdefault(sampler_steps(c["sampler"]) or k, []).append(c)
            if backbone == "gaussian":
                if points:
                    ax.axhline(np.mean([c["success_rate"] for c in pick]), color=color, ls="--", label="gaussian (MSE)")
                continue
            xs = sorted(points)
            ys = [np.mean([c["success_rate"] for c in points[x]]) for x in xs]
            ddim = [j for j, x in enumerate(xs) if any(c["sampler"] != "ddpm" for c in points[x])]
            ax.plot([xs[j] for j in ddim], [ys[j] for j in ddim], "o-", color=color, label=f"{backbone} DDIM")
            if k in points and any(c["sampler"] == "ddpm" for c in points[k]):
                ax.plot([k], [ys[xs.index(k)]], "s", color=color, ms=8, mfc="none", label=f"{backbone} DDPM {k}")
            if skill is not None:
                lo = [points[x][0]["success_rate"] - points[x][0]["ci_low"] for x in xs]
                hi = [points[x][0]["ci_high"] - points[x][0]["success_rate"] for x in xs]
                ax.errorbar(xs, ys, yerr=[lo, hi], fmt="none", color=color, alpha=0.4, capsize=2)
        ax.set_xscale("log")
        ax.set_xticks([2, 5, 10, k], [2, 5, 10, f"{k}\n(DDPM)"])
        ax.minorticks_off()
        ax.set_xlabel("denoising steps")
        ax.set_title(skill or "mean over skills")
        ax.set_ylim(0, 1.02)
    axes[0].set_ylabel("real success")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)


def plot_mode_shares(data: dict[str, Any], path: Path) -> None:
    """Per skill, stacked bars of the strategy shares of the successful episodes per configuration (DDPM or MSE
    sampler), the demos' labelled shares first; n = successful episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common import save_figure

    skills, k = data["skills"], data["denoising_steps"]
    fig, axes = plt.subplots(1, len(skills), figsize=(4.2 * len(skills), 3.8), squeeze=False)
    for ax, skill in zip(axes[0], skills):
        if skill not in data["demos"]:
            continue
        modes = data["demos"][skill]["modes"]
        bars = [("demos", [data["demos"][skill]["demo_share"][m] or 0.0 for m in modes] + [0.0],
                 data["demos"][skill]["labelled"])]
        for c in data["cells"]:
            if c["skill"] == skill and c["sampler"] in ("ddpm", "mse"):
                shares = [c["modes"]["rollout_share"][m] or 0.0 for m in modes] + [c["modes"]["between"] or 0.0]
                bars.append((row_name(c, c["sampler"], k).replace(" · ", "\n"), shares, c["modes"]["rollouts"]))
        bottom = np.zeros(len(bars))
        for j, label in enumerate([*modes, BETWEEN]):
            values = np.array([b[1][j] for b in bars])
            ax.bar(range(len(bars)), values, bottom=bottom, color="lightgray" if label == BETWEEN else f"C{j}",
                   label=label)
            bottom += values
        for i, b in enumerate(bars):
            ax.text(i, 1.01, f"n {b[2]}", ha="center", fontsize=7)
        ax.set_xticks(range(len(bars)), [b[0] for b in bars], rotation=60, fontsize=7, ha="right")
        ax.set_ylim(0, 1.1)
        ax.set_title(skill)
        ax.legend(fontsize=7, loc="lower left")
    axes[0][0].set_ylabel("share of successful episodes")
    fig.tight_layout()
    save_figure(fig, path)


def main() -> None:
    """Measure the matrix and write its JSON, table and plots."""
    args = parse_args()
    torch.set_num_threads(args.threads)
    matrix = Matrix(args)
    matrix.run()
    if args.retime > 0 and matrix.cells:
        matrix.retime(args.retime)
    matrix.write()
    print(f"wrote {args.out} ({len(matrix.cells)} cells, {len(matrix.failures)} failures, "
          f"{(time.perf_counter() - matrix.start) / 60:.1f} min)", flush=True)


if __name__ == "__main__":
    main()

"""Stage report_language: the language models' tables and chains plot → data/report/language.md.

The language pipeline's report (language/dvc.yaml): per skill, each language model's success with
training and with held-out phrasings beside the skill's own base policy (from the default report's
summary.json), then CALVIN-style chains per model and phrasing split, and a plot of the chains'
success per position (data/plots/report_language_chains.png).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params
from diwa.errors import DataError
from diwa.tracking import stage_run
from stages.common import parse_args, read_metrics, repo_root, require_keys, run_main, save_figure, write_text
from stages.report import interval, percent

CHAINS_PLOT = paths.plot("report_language_chains")
_MODEL_NAMES = {"planner": "LAD planner", "policy": "plan-free policy",
                "finetuned": "plan-free policy fine-tuned in imagination", "gaussian": "Gaussian (MSE) policy"}
_SPLIT_NAMES = {"train": "training", "heldout": "held-out"}


def _in_order(models: dict[str, Any]) -> dict[str, Any]:
    """The models in _MODEL_NAMES' order (JSON sorts keys), any other after them."""
    rank = {name: i for i, name in enumerate(_MODEL_NAMES)}
    return dict(sorted(models.items(), key=lambda item: rank.get(item[0], len(rank))))


def markdown(summary: dict[str, Any]) -> str:
    """The language report: the per-skill table, then the chains table where chains were evaluated."""
    lines = ["# Language: one model for every skill, from an instruction", "", *language_lines(summary)]
    if any("chains" in m for m in summary["language"]["models"].values()):
        lines += ["", *chain_lines(summary)]
    return "\n".join(lines) + "\n"


def language_lines(summary: dict[str, Any]) -> list[str]:
    """The language models' table: one model for all skills from an instruction, beside each skill's own policy."""
    models = _in_order(summary["language"]["models"])
    head = " | ".join(f"{_MODEL_NAMES.get(m, m)}, {split} phrasings" for m in models for split in ("training", "held-out"))
    lines = ["One language-conditioned model for every skill (data/metrics/language/eval.json), the same evaluation "
             "starts, seed 0:", "", f"| skill | its own base policy | {head} |",
             "| --- | --- |" + " --- |" * (2 * len(models))]
    for skill in next(iter(models.values()))["skills"]:
        own = summary["skills"].get(skill, {}).get("base")
        cells = [interval(r) for m in models.values() for r in (m["skills"][skill]["train"], m["skills"][skill]["heldout"])]
        lines.append(f"| {skill} | {percent(own['success_rate']) if own else '—'} | " + " | ".join(cells) + " |")
    means = [f"**{percent(m[k])}**" for m in models.values() for k in ("mean_train", "mean_heldout")]
    lines.append(f"| **mean** | {percent(summary['mean_base'])} | " + " | ".join(means) + " |")
    return lines




def chain_lines(summary: dict[str, Any]) -> list[str]:
    """The language models' chains table: per model and phrasing split, CALVIN's average length and rates 1..L."""
    models = {n: m["chains"] for n, m in _in_order(summary["language"]["models"]).items() if "chains" in m}
    first = next(iter(next(iter(models.values())).values()))
    length, seeds = first["length"], summary["language"].get("chain_seeds")
    where = f" (seeds {seeds[0]}-{seeds[1]})" if seeds else ""
    lines = [f"Chains of {length} instructions in a row from {first['chains']} reset scenes{where}, each feasible "
             "after the previous ones (CALVIN's average successful length, 0-" f"{length}; the share of chains "
             "completing at least k, 95% Wilson interval):", "",
             "| model | phrasings | average length | " + " | ".join(f"{k}" for k in range(1, length + 1)) + " |",
             "| --- | --- | --- |" + " --- |" * length]
    for name, splits in models.items():
        for split, r in sorted(splits.items(), key=lambda item: list(_SPLIT_NAMES).index(item[0])
                               if item[0] in _SPLIT_NAMES else len(_SPLIT_NAMES)):  # training first (JSON sorts keys)
            cells = [interval(p) for p in r["positions"]]
            lines.append(f"| {_MODEL_NAMES.get(name, name)} | {_SPLIT_NAMES.get(split, split)} | "
                         f"**{r['average_length']:.2f}** | " + " | ".join(cells) + " |")
    return lines


def _chains_plot(summary: dict[str, Any]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    models = _in_order(summary.get("language", {}).get("models", {}))
    lines = [(name, split, r) for name, m in models.items() for split, r in sorted(m.get("chains", {}).items())]
    for i, (name, split, r) in enumerate(lines):  # shifted a little sideways so that the intervals do not hide
        k = [p["position"] + 0.06 * (i - (len(lines) - 1) / 2) for p in r["positions"]]
        rate = np.array([p["success_rate"] for p in r["positions"]])
        err = np.array([[p["success_rate"] - p["ci_low"] for p in r["positions"]],
                        [p["ci_high"] - p["success_rate"] for p in r["positions"]]])
        ax.errorbar(k, rate, yerr=err, capsize=3, marker="o", linestyle="-" if split == "train" else "--",
                    color=f"C{list(models).index(name)}", alpha=1.0 if split == "train" else 0.6,
                    label=f"{_MODEL_NAMES.get(name, name)}, {_SPLIT_NAMES.get(split, split)} "
                          f"(avg len {r['average_length']:.2f})")
        ax.set_xticks(range(1, len(r["positions"]) + 1))
    if lines:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no language chains evaluated", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylim(0, 1)
    ax.set_xlabel("chain position k")
    ax.set_ylabel("chains completing ≥ k (real simulator)")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["tracking"], args.overrides)
    root = repo_root()
    language = read_metrics(root, paths.metrics("language/eval"), "evaluate_language")
    if language is None:
        raise DataError(f"{paths.metrics('language/eval')} is missing: run `dvc repro language/dvc.yaml`")
    report = read_metrics(root, paths.REPORT_JSON, "report")
    if report is None:
        raise DataError(f"{paths.REPORT_JSON} is missing: run `dvc repro report`")
    summary = {"language": require_keys(language, ["models"], paths.metrics("language/eval"), "evaluate_language"),
               **require_keys(report, ["skills", "mean_base"], paths.REPORT_JSON, "report")}
    with stage_run("report_language", repo_root=root, cfg=params.tracking, params={}) as run:
        table = markdown(summary)
        write_text(root / paths.LANGUAGE_REPORT_MD, table)
        save_figure(_chains_plot(summary), root / CHAINS_PLOT)
        for path in (paths.LANGUAGE_REPORT_MD, CHAINS_PLOT):
            run.log_artifact(root / path)
        run.log_metrics({f"{name}/mean_{split}": m[f"mean_{split}"] for name, m in summary["language"]["models"].items()
                         for split in ("train", "heldout")})
    print(table)


if __name__ == "__main__":
    run_main(main)

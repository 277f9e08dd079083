"""Stage report: one table over skills (base, fine-tuned, difference with 95% intervals) → data/report/.

Reads only metrics files (data/metrics/eval, finetune, classifier, world_model): writes
data/report/summary.json and summary.md, and plots of real success per skill and of imagined
against real success before and after fine-tuning.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from diwa.config import load_stage_params
from diwa.evaluation import difference_interval
from diwa.tracking import stage_run
from stages.common import parse_args, repo_root, run_main, save_figure, write_json, write_text

SUCCESS_PLOT = "data/plots/report_success.png"
IMAGINED_PLOT = "data/plots/report_imagined_vs_real.png"


def _read(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def skill_row(root: Path, skill: str) -> dict[str, Any]:
    """The report's numbers for one skill, from its metrics files."""
    evaluation = _read(root / f"data/metrics/eval/{skill}.json")
    if evaluation is None or "base" not in evaluation:
        raise FileNotFoundError(f"data/metrics/eval/{skill}.json: no evaluation of {skill} (run evaluate)")
    keys = ("success_rate", "ci_low", "ci_high", "episodes", "successes")
    row: dict[str, Any] = {"base": {k: evaluation["base"][k] for k in keys}}
    if "finetuned" in evaluation:
        b, f = evaluation["base"], evaluation["finetuned"]
        row["finetuned"] = {k: f[k] for k in keys}
        low, high = difference_interval(b["successes"], b["episodes"], f["successes"], f["episodes"])
        row["difference"] = {"value": f["success_rate"] - b["success_rate"], "ci_low": low, "ci_high": high}
    finetune = _read(root / f"data/metrics/finetune/{skill}.json")
    if finetune is not None:
        row["imagined_success_rate"] = finetune["imagined_success_rate"]
        row["env_steps"] = finetune["env_steps"]
    classifier = _read(root / f"data/metrics/classifier/{skill}.json")
    if classifier is not None:
        row["classifier_f1"] = classifier.get("f1")
    online = _read(root / f"data/metrics/finetune_online/{skill}.json")
    if online is not None:
        row["online_steps_to_match"] = online.get("steps_to_match")
    return row


def summarise(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Means over skills (and the pooled difference interval) on top of the per-skill rows."""
    base = [r["base"]["success_rate"] for r in rows.values()]
    out: dict[str, Any] = {"skills": rows, "mean_base": float(np.mean(base))}
    tuned = [r for r in rows.values() if "finetuned" in r]
    if len(tuned) == len(rows):
        out["mean_finetuned"] = float(np.mean([r["finetuned"]["success_rate"] for r in tuned]))
        out["mean_difference"] = out["mean_finetuned"] - out["mean_base"]
        kb = sum(r["base"]["successes"] for r in tuned)
        nb = sum(r["base"]["episodes"] for r in tuned)
        kf = sum(r["finetuned"]["successes"] for r in tuned)
        nf = sum(r["finetuned"]["episodes"] for r in tuned)
        out["pooled_difference_ci"] = list(difference_interval(kb, nb, kf, nf))
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table."""
    lines = ["| skill | base | fine-tuned | difference (95% CI) | imagined success (first → last) | env steps |",
             "| --- | --- | --- | --- | --- | --- |"]
    for skill, r in summary["skills"].items():
        b = r["base"]
        base = f"{_pct(b['success_rate'])} [{_pct(b['ci_low'])}, {_pct(b['ci_high'])}]"
        tuned, diff = "—", "—"
        if "finetuned" in r:
            f, d = r["finetuned"], r["difference"]
            tuned = f"{_pct(f['success_rate'])} [{_pct(f['ci_low'])}, {_pct(f['ci_high'])}]"
            diff = f"{100 * d['value']:+.0f} pts [{100 * d['ci_low']:+.0f}, {100 * d['ci_high']:+.0f}]"
        imagined = "—"
        if "imagined_success_rate" in r:
            i = r["imagined_success_rate"]
            imagined = f"{_pct(i['first'])} → {_pct(i['last'])}"
        lines.append(f"| {skill} | {base} | {tuned} | {diff} | {imagined} | {r.get('env_steps', '—')} |")
    mean = f"| **mean** | {_pct(summary['mean_base'])} |"
    if "mean_finetuned" in summary:
        lo, hi = summary["pooled_difference_ci"]
        mean += (f" {_pct(summary['mean_finetuned'])} | {100 * summary['mean_difference']:+.0f} pts "
                 f"[{100 * lo:+.0f}, {100 * hi:+.0f}] (pooled) | | |")
    else:
        mean += " — | — | | |"
    return "\n".join(lines + [mean]) + "\n"


def _success_plot(summary: dict[str, Any]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    skills = list(summary["skills"])
    x = np.arange(len(skills))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(skills)), 3.6))
    for offset, name, colour in ((-0.2, "base", "tab:gray"), (0.2, "finetuned", "tab:blue")):
        rows = [summary["skills"][s].get(name) for s in skills]
        if any(r is None for r in rows):
            continue
        rate = np.array([r["success_rate"] for r in rows])
        err = np.array([[r["success_rate"] - r["ci_low"] for r in rows],
                        [r["ci_high"] - r["success_rate"] for r in rows]])
        ax.bar(x + offset, rate, 0.4, yerr=err, capsize=3, label=name, color=colour)
    ax.set_xticks(x, [s.replace("_", "\n") for s in skills], fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (real simulator)")
    ax.legend()
    fig.tight_layout()
    return fig


def _imagined_plot(summary: dict[str, Any]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.2))
    for skill, r in summary["skills"].items():
        if "imagined_success_rate" not in r or "finetuned" not in r:
            continue
        i = r["imagined_success_rate"]
        xs, ys = [i["first"], i["last"]], [r["base"]["success_rate"], r["finetuned"]["success_rate"]]
        ax.annotate("", xy=(xs[1], ys[1]), xytext=(xs[0], ys[0]), arrowprops={"arrowstyle": "->", "alpha": 0.6})
        ax.scatter(xs[1], ys[1], s=12)
        ax.text(xs[1], ys[1], skill, fontsize=7)
    ax.plot([0, 1], [0, 1], ":", color="gray")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("imagined success (first → last iteration)")
    ax.set_ylabel("real success (base → fine-tuned)")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["demos", "tracking"], args.overrides)
    root = repo_root()
    rows = {skill: skill_row(root, skill) for skill in params.demos.skills}
    summary = summarise(rows)
    world_model = _read(root / "data/metrics/world_model.json")
    if world_model is not None:
        summary["world_model_val_loss"] = world_model["val_loss"]
    with stage_run("report", repo_root=root, cfg=params.tracking, params={"skills": params.demos.skills}) as run:
        write_json(root / "data/report/summary.json", summary)
        table = markdown(summary)
        write_text(root / "data/report/summary.md", table)
        save_figure(_success_plot(summary), root / SUCCESS_PLOT)
        save_figure(_imagined_plot(summary), root / IMAGINED_PLOT)
        for path in (SUCCESS_PLOT, IMAGINED_PLOT, "data/report/summary.md", "data/report/summary.json"):
            run.log_artifact(root / path)
        flat = {"mean_base": summary["mean_base"]}
        for key in ("mean_finetuned", "mean_difference"):
            if key in summary:
                flat[key] = summary[key]
        for skill, r in rows.items():
            flat[f"{skill}/base"] = r["base"]["success_rate"]
            if "finetuned" in r:
                flat[f"{skill}/finetuned"] = r["finetuned"]["success_rate"]
        run.log_metrics(flat)
    print(table)


if __name__ == "__main__":
    run_main(main)

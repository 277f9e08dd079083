"""Stage report: one table over skills (base, fine-tuned, difference with 95% intervals) → data/report/.

Reads only metrics files (data/metrics/eval, finetune, classifier, world_model), for every seed of
params `seeds`: a skill's success pools the episodes of all its seeds (Wilson and Newcombe
intervals on the pooled counts) and, with several seeds, the spread of the difference over seeds
is given too. It writes
data/report/summary.json and summary.md, and plots of real success per skill and of imagined
against real success before and after fine-tuning.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from diwa.config import load_stage_params
from diwa.evaluation import difference_interval, wilson_interval
from diwa.tracking import stage_run
from diwa.paths import online_metrics, run_key
from stages.common import parse_args, repo_root, run_main, save_figure, write_json, write_text

SUCCESS_PLOT = "data/plots/report_success.png"
IMAGINED_PLOT = "data/plots/report_imagined_vs_real.png"


def _read(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def _pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Success over all episodes of all seeds, with its Wilson interval."""
    k, n = sum(r["successes"] for r in runs), sum(r["episodes"] for r in runs)
    low, high = wilson_interval(k, n)
    return {"success_rate": k / n, "ci_low": low, "ci_high": high, "episodes": n, "successes": k}


def _mean_of(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _mean_levels(runs: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per action-noise level, the mean real and imagined success drops over several runs' sensitivity blocks."""
    return [{"noise": group[0]["noise"], **{k: _mean_of([g[k] for g in group]) for k in ("real_drop", "imagined_drop")}}
            for group in zip(*runs)]


def _mean_branching(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several seeds' branching blocks: decision and flip counts summed, rates and correlations averaged."""
    keys = runs[0]["by_key"]
    return {"points": sum(r["points"] for r in runs), "real_flips": sum(r["real_flips"] for r in runs),
            "by_key": {k: {m: _mean_of([r["by_key"].get(k, {}).get(m) for r in runs])
                           for m in ("real", "imagined", "correlation")} for k in keys},
            **{m: _mean_of([r[m] for r in runs])
               for m in ("imagined_flip_given_real_flip", "imagined_flip_given_no_real_flip")}}


def skill_row(root: Path, skill: str, seeds: Sequence[int] = (0,)) -> dict[str, Any]:
    """The report's numbers for one skill: every seed's metrics files, pooled over seeds."""
    evaluations = []
    for seed in seeds:
        evaluation = _read(root / f"data/metrics/eval/{run_key(skill, seed)}.json")
        if evaluation is None or "base" not in evaluation:
            raise FileNotFoundError(f"data/metrics/eval/{run_key(skill, seed)}.json: no evaluation of {skill} "
                                    f"with seed {seed} (run evaluate)")
        evaluations.append(evaluation)
    row: dict[str, Any] = {"seeds": list(seeds), "base": _pooled([e["base"] for e in evaluations])}
    by_seed: dict[str, dict[str, Any]] = {str(s): {"base": e["base"]["success_rate"]} for s, e in zip(seeds, evaluations)}
    if all("finetuned" in e for e in evaluations):
        row["finetuned"] = _pooled([e["finetuned"] for e in evaluations])
        b, f = row["base"], row["finetuned"]
        low, high = difference_interval(b["successes"], b["episodes"], f["successes"], f["episodes"])
        row["difference"] = {"value": f["success_rate"] - b["success_rate"], "ci_low": low, "ci_high": high}
        diffs = []
        for s, e in zip(seeds, evaluations):
            by_seed[str(s)]["finetuned"] = e["finetuned"]["success_rate"]
            diffs.append(e["finetuned"]["success_rate"] - e["base"]["success_rate"])
            by_seed[str(s)]["difference"] = diffs[-1]
        if len(diffs) > 1:
            row["difference"]["seed_sd"] = float(np.std(diffs, ddof=1))
    dynamics = {e.get("imagination_dynamics") for e in evaluations} - {None}
    if dynamics:  # what stepped imagination in the evaluation's imagined columns (finetune.dynamics)
        row["imagination_dynamics"] = "/".join(sorted(dynamics))
    for name in ("base", "finetuned"):  # imagination from the evaluation starts (evaluate.imagined_repeats)
        imagined = _mean_of([e.get(name, {}).get("imagination", {}).get("imagined_success_rate") for e in evaluations])
        if imagined is not None:
            row.setdefault("imagined_at_eval", {})[name] = imagined
    # the base policy's real episodes, replayed in imagination and on their own filtered frames: does the
    # reward tell success from failure?
    for block in ("replay", "filtered"):
        rates = {k: _mean_of([e["base"].get(block, {}).get(k) for e in evaluations])
                 for k in ("given_real_success", "given_real_failure")}
        if any(v is not None for v in rates.values()):
            row[block] = rates
    # the base policy with action noise: how much of its real success drop imagination sees
    levels = [e.get("sensitivity") for e in evaluations]
    if all(levels):
        row["sensitivity"] = _mean_levels(levels)
    # the base policy's real episodes branched at every decision: does imagination see what a different action does?
    branchings = [e.get("branching") for e in evaluations]
    if all(branchings):
        row["branching"] = _mean_branching(branchings)
    row["by_seed"] = by_seed
    finetunes = [_read(root / f"data/metrics/finetune/{run_key(skill, seed)}.json") for seed in seeds]
    if all(f is not None for f in finetunes):
        row["imagined_success_rate"] = {k: _mean_of([f["imagined_success_rate"][k] for f in finetunes])
                                        for k in ("first", "last")}
        row["env_steps"] = sum(f["env_steps"] for f in finetunes)
    classifier = _read(root / f"data/metrics/classifier/{skill}.json")
    if classifier is not None:
        row["classifier_f1"] = classifier.get("f1")
    onlines = [_read(root / online_metrics(skill, seed)) for seed in seeds]
    if any(o is not None for o in onlines):
        row["online_steps_to_match"] = [o.get("steps_to_match") if o else None for o in onlines]
        row["online_env_steps"] = [o.get("env_steps") if o else None for o in onlines]
        evaluated = [o["evaluation"] for o in onlines if o and "evaluation" in o]
        if evaluated:  # its final policy on the evaluation starts, pooled over the seeds that have one
            successes, episodes = sum(e["successes"] for e in evaluated), sum(e["episodes"] for e in evaluated)
            row["online_success_rate"] = successes / episodes
            row["online_evaluated_seeds"] = len(evaluated)
    return row


def summarise(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Means over skills (and the pooled difference interval) on top of the per-skill rows."""
    base = [r["base"]["success_rate"] for r in rows.values()]
    out: dict[str, Any] = {"skills": rows, "mean_base": float(np.mean(base))}
    online = [r.get("online_success_rate") for r in rows.values()]
    if all(v is not None for v in online):
        out["mean_online_success_rate"] = float(np.mean(online))
    tuned = [r for r in rows.values() if "finetuned" in r]
    if len(tuned) == len(rows):
        out["mean_finetuned"] = float(np.mean([r["finetuned"]["success_rate"] for r in tuned]))
        out["mean_difference"] = out["mean_finetuned"] - out["mean_base"]
        kb = sum(r["base"]["successes"] for r in tuned)
        nb = sum(r["base"]["episodes"] for r in tuned)
        kf = sum(r["finetuned"]["successes"] for r in tuned)
        nf = sum(r["finetuned"]["episodes"] for r in tuned)
        out["pooled_difference_ci"] = list(difference_interval(kb, nb, kf, nf))
        seeds = next(iter(rows.values()))["seeds"]
        out["mean_difference_by_seed"] = {str(s): float(np.mean([r["by_seed"][str(s)]["difference"] for r in tuned]))
                                          for s in seeds}
        if len(seeds) > 1:
            out["mean_difference_seed_sd"] = float(np.std(list(out["mean_difference_by_seed"].values()), ddof=1))
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table."""
    seeds = next(iter(summary["skills"].values()))["seeds"]
    lines = [f"Seeds {seeds}: each skill pools the evaluation episodes of every seed.", "",
             "| skill | base | fine-tuned | difference (95% CI) | imagined success in fine-tuning (first → last) "
             "| imagined success from the evaluation starts (base → fine-tuned) "
             "| the reward on the base's real episodes, success if real success / failure: actions replayed in "
             "imagination · on the real filtered frames "
             "| base + action noise σ: success drop real / imagined | env steps "
             "| online DPPO (real simulator, oracle reward): success · env steps to match the fine-tuned |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for skill, r in summary["skills"].items():
        b = r["base"]
        base = f"{_pct(b['success_rate'])} [{_pct(b['ci_low'])}, {_pct(b['ci_high'])}]"
        tuned, diff = "—", "—"
        if "finetuned" in r:
            f, d = r["finetuned"], r["difference"]
            tuned = f"{_pct(f['success_rate'])} [{_pct(f['ci_low'])}, {_pct(f['ci_high'])}]"
            diff = f"{100 * d['value']:+.0f} pts [{100 * d['ci_low']:+.0f}, {100 * d['ci_high']:+.0f}]"
            if "seed_sd" in d:
                diff += f" (sd over seeds {100 * d['seed_sd']:.0f})"
        imagined, at_eval = "—", "—"
        if "imagined_success_rate" in r:
            i = r["imagined_success_rate"]
            imagined = f"{_pct(i['first'])} → {_pct(i['last'])}"
        if "imagined_at_eval" in r:
            at_eval = " → ".join(_pct(r["imagined_at_eval"][k]) for k in ("base", "finetuned") if k in r["imagined_at_eval"])
        replay = " · ".join(" / ".join("—" if r[block][k] is None else _pct(r[block][k])
                                       for k in ("given_real_success", "given_real_failure"))
                            for block in ("replay", "filtered") if block in r) or "—"
        noisy = _sensitivity_cell(r["sensitivity"]) if "sensitivity" in r else "—"
        online = "—"
        if "online_steps_to_match" in r:
            online = ", ".join("not reached" if v is None else f"{v:,}" for v in r["online_steps_to_match"])
            if "online_env_steps" in r:
                online += f" (of {', '.join('—' if v is None else f'{v:,}' for v in r['online_env_steps'])})"
            if "online_success_rate" in r:
                online = f"{_pct(r['online_success_rate'])} · {online}"
        lines.append(f"| {skill} | {base} | {tuned} | {diff} | {imagined} | {at_eval} | {replay} | {noisy} | {r.get('env_steps', '—')} "
                     f"| {online} |")
    online_mean = f" {_pct(summary['mean_online_success_rate'])}" if "mean_online_success_rate" in summary else ""
    mean = f"| **mean** | {_pct(summary['mean_base'])} |"
    if "mean_finetuned" in summary:
        lo, hi = summary["pooled_difference_ci"]
        mean += (f" {_pct(summary['mean_finetuned'])} | {100 * summary['mean_difference']:+.0f} pts "
                 f"[{100 * lo:+.0f}, {100 * hi:+.0f}] (pooled)"
                 + (f", sd over seeds {100 * summary['mean_difference_seed_sd']:.0f}"
                    if "mean_difference_seed_sd" in summary else "") + f" | | | | {_mean_sensitivity(summary)} | |{online_mean} |")
    else:
        mean += f" — | — | | | | {_mean_sensitivity(summary)} | |{online_mean} |"
    dynamics = sorted({r["imagination_dynamics"] for r in summary["skills"].values() if "imagination_dynamics" in r})
    note = []
    if dynamics:
        names = {"state": "the state dynamics MLP, its frames filtered by the world model",
                 "rssm": "the world model's prior"}
        note = ["", "Imagination in this table (fine-tuning's and the evaluation's) steps with "
                + " and ".join(names.get(d, d) for d in dynamics) + " (finetune.dynamics)."]
    return "\n".join(lines + [mean] + note) + "\n" + branching_markdown(summary)


def _signed(x: float | None) -> str:
    """'+0.26' ('—' for None): a correlation."""
    return "—" if x is None else f"{x:+.2f}"


def _divergence_cell(block: dict[str, Any] | None) -> str:
    """'0.007 / 0.010 (+0.26)': mean divergence of the branches real / imagined, and their correlation."""
    if block is None or block["real"] is None:
        return "—"
    return f"{block['real']:.3f} / {block['imagined']:.3f} ({_signed(block['correlation'])})"


def branching_markdown(summary: dict[str, Any]) -> str:
    """The branch check as a Markdown table (empty when no skill ran it)."""
    rows = {skill: r["branching"] for skill, r in summary["skills"].items() if "branching" in r}
    if not rows:
        return ""
    keys = list(next(iter(rows.values()))["by_key"])

    def rate(x: float | None) -> str:
        return "—" if x is None else _pct(x)

    lines = ["", "Does imagination see what a different action does? The base policy's first real episodes, "
             "branched at every decision: its chunk against the same chunk plus noise, each followed by more policy "
             "chunks, for real (simulator state restored) and in the world model's imagination (its prior, from the "
             "filtered features).", "",
             "| skill | decisions | " + " | ".join(f"{k} divergence real / imagined (correlation)" for k in keys)
             + " | real outcome flips | imagined reward flips if real flip / no real flip |",
             "| --- | --- | " + " | ".join("---" for _ in keys) + " | --- | --- |"]
    for skill, b in rows.items():
        cells = [_divergence_cell(b["by_key"].get(k)) for k in keys]
        lines.append(f"| {skill} | {b['points']} | " + " | ".join(cells) + f" | {b['real_flips']} | "
                     f"{rate(b['imagined_flip_given_real_flip'])} / {rate(b['imagined_flip_given_no_real_flip'])} |")
    mean_corr = [_signed(_mean_of([b["by_key"].get(k, {}).get("correlation") for b in rows.values()])) for k in keys]
    given = [_mean_of([b[m] for b in rows.values()])
             for m in ("imagined_flip_given_real_flip", "imagined_flip_given_no_real_flip")]
    points, flips = sum(b["points"] for b in rows.values()), sum(b["real_flips"] for b in rows.values())
    lines.append(f"| **mean** | {points} | " + " | ".join(f"({c})" for c in mean_corr)
                 + f" | {flips} | {rate(given[0])} / {rate(given[1])} |")
    return "\n".join(lines) + "\n"


def _sensitivity_cell(levels: list[dict[str, Any]]) -> str:
    """'σ 0.3: 34 / 5 pts' (real / imagined success drop) per action-noise level."""
    return ", ".join(f"σ {lv['noise']:g}: {100 * lv['real_drop']:.0f} / {100 * lv['imagined_drop']:.0f} pts"
                     for lv in levels)


def _mean_sensitivity(summary: dict[str, Any]) -> str:
    """The sensitivity cell of the mean row: drops averaged over the skills that measured them."""
    return _sensitivity_cell(_mean_levels([r["sensitivity"] for r in summary["skills"].values() if "sensitivity" in r]))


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
    rows = {skill: skill_row(root, skill, params.seeds) for skill in params.demos.skills}
    summary = summarise(rows)
    world_model = _read(root / "data/metrics/world_model.json")
    if world_model is not None:
        summary["world_model_val_loss"] = world_model["val_loss"]
    with stage_run("report", repo_root=root, cfg=params.tracking, params={"skills": params.demos.skills,
                                                                               "seeds": params.seeds}) as run:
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

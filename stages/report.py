"""Stage report: one table over skills (base, fine-tuned, difference with 95% intervals) → data/report/.

Reads only metrics files (data/metrics/eval, finetune, classifier, world_model), for every seed of
params `seeds`: a skill's success pools the episodes of all its seeds (Wilson and Newcombe
intervals on the pooled counts) and, with several seeds, the spread of the difference over seeds
is given too. Where the evaluations recognised strategies (evaluate's `modes`), a mode-coverage table
follows: each strategy's share in the demos and among each policy's successful episodes. It writes
data/report/summary.json and summary.md, and plots of real success per skill and of imagined
against real success before and after fine-tuning. The language models have their own report
(stages/report_language.py, in the language pipeline).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from diwa import paths
from diwa.config import load_stage_params
from diwa.errors import DataError
from diwa.evaluation import difference_interval, wilson_interval
from diwa.evaluation.modes import BETWEEN
from diwa.tracking import stage_run
from stages.common import (parse_args, read_metrics, repo_root, require_keys, run_main, save_figure, write_json,
                           write_text)

SUCCESS_PLOT = paths.plot("report_success")
IMAGINED_PLOT = paths.plot("report_imagined_vs_real")
_COUNTS = ("success_rate", "successes", "episodes")  # what pooling needs of an evaluated policy


def _evaluation(root: Path, skill: str, seed: int) -> dict[str, Any]:
    """One seed's evaluation metrics, checked for the counts the report pools."""
    rel, stage = paths.metrics("eval", paths.run_key(skill, seed)), f"evaluate@{skill}-{seed}"
    evaluation = read_metrics(root, rel, stage)
    if evaluation is None:
        raise DataError(f"{rel}: no evaluation of {skill} with seed {seed} (run stage {stage})")
    names = ["base", *(["finetuned"] if "finetuned" in evaluation else [])]
    require_keys(evaluation, [f"{name}.{k}" for name in names for k in _COUNTS], rel, stage)
    for name in names:
        k, n = evaluation[name]["successes"], evaluation[name]["episodes"]
        if not (isinstance(k, int) and isinstance(n, int) and 0 <= k <= n and n > 0):
            raise DataError(f"{rel}: {name} has {k!r} successes in {n!r} episodes; re-run stage {stage}")
    return evaluation


def _pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Success over all episodes of all seeds, with its Wilson interval."""
    k, n = sum(r["successes"] for r in runs), sum(r["episodes"] for r in runs)
    low, high = wilson_interval(k, n)
    return {"success_rate": k / n, "ci_low": low, "ci_high": high, "episodes": n, "successes": k}


def _mean_of(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def skill_row(root: Path, skill: str, seeds: Sequence[int] = (0,)) -> dict[str, Any]:
    """The report's numbers for one skill: every seed's metrics files, pooled over seeds."""
    evaluations = [_evaluation(root, skill, seed) for seed in seeds]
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
    if dynamics:  # what stepped imagination in the evaluation's imagined columns (imagination.dynamics)
        row["imagination_dynamics"] = "/".join(sorted(dynamics))
    for name in ("base", "finetuned"):  # imagination from the evaluation starts (evaluate.imagined_repeats)
        imagined = _mean_of([e.get(name, {}).get("imagination", {}).get("imagined_success_rate") for e in evaluations])
        if imagined is not None:
            row.setdefault("imagined_at_eval", {})[name] = imagined
    row["by_seed"] = by_seed
    row.update(_modes_part(evaluations))
    row.update(_finetune_part(root, skill, seeds))
    classifier = read_metrics(root, paths.metrics("classifier", skill), f"train_classifier@{skill}")
    if classifier is not None:
        row["classifier_f1"] = classifier.get("f1")
    row.update(_online_part(root, skill, seeds))
    return row


def _modes_part(evaluations: list[dict[str, Any]]) -> dict[str, Any]:
    """Mode coverage pooled over seeds: each policy's recognised counts summed; the demos' shares and the
    recogniser's accuracy are the first seed's (every seed reads the same demos); {} without `modes`."""
    first = evaluations[0]["base"].get("modes")
    if first is None:
        return {}
    out: dict[str, Any] = {"modes": first["modes"], "demo_share": first["demo_share"], "accuracy": first["accuracy"]}
    for name in ("base", "finetuned"):
        blocks = [e.get(name, {}).get("modes") for e in evaluations]
        if any(b is None for b in blocks):
            continue
        n = sum(b["rollouts"] for b in blocks)
        counts = {m: sum(b["rollout_counts"][m] for b in blocks) for m in (*first["modes"], BETWEEN)}
        out[name] = {"share": {m: counts[m] / n if n else None for m in first["modes"]},
                     "between": counts[BETWEEN] / n if n else None, "rollouts": n}
    return {"modes": out}


def _finetune_part(root: Path, skill: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Fine-tuning's imagined success (first → last, mean over seeds) and env steps, if every seed has one."""
    files = [(paths.metrics("finetune", paths.run_key(skill, s)), f"finetune@{skill}-{s}") for s in seeds]
    finetunes = [read_metrics(root, rel, stage) for rel, stage in files]
    if any(f is None for f in finetunes):
        return {}
    for f, (rel, stage) in zip(finetunes, files):
        require_keys(f, ["imagined_success_rate.first", "imagined_success_rate.last", "env_steps"], rel, stage)
    return {"imagined_success_rate": {k: _mean_of([f["imagined_success_rate"][k] for f in finetunes])
                                      for k in ("first", "last")},
            "env_steps": sum(f["env_steps"] for f in finetunes)}


def _online_part(root: Path, skill: str, seeds: Sequence[int]) -> dict[str, Any]:
    """The online DPPO baseline per seed (steps to match, env steps) and its success pooled over evaluated seeds."""
    files = [(paths.online_metrics(skill, s), f"finetune_online@{skill}-{s}") for s in seeds]
    onlines = [read_metrics(root, rel, stage) for rel, stage in files]
    if all(o is None for o in onlines):
        return {}
    out: dict[str, Any] = {"online_steps_to_match": [o.get("steps_to_match") if o else None for o in onlines],
                           "online_env_steps": [o.get("env_steps") if o else None for o in onlines]}
    evaluated = [require_keys(o, ["evaluation.successes", "evaluation.episodes"], rel, stage)["evaluation"]
                 for o, (rel, stage) in zip(onlines, files) if o and "evaluation" in o]
    successes, episodes = sum(e["successes"] for e in evaluated), sum(e["episodes"] for e in evaluated)
    if episodes:  # its final policy on the evaluation starts, pooled over the seeds that have one
        out["online_success_rate"] = successes / episodes
        out["online_evaluated_seeds"] = len(evaluated)
    return out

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


def percent(x: float) -> str:
    return f"{100 * x:.0f}%"


def interval(block: dict[str, Any]) -> str:
    """'30% [18%, 45%]': a success rate and its 95% interval."""
    return f"{percent(block['success_rate'])} [{percent(block['ci_low'])}, {percent(block['ci_high'])}]"


def _online_cell(r: dict[str, Any]) -> str:
    """'90% · 2,880, not reached (of 14,400, —)': the online baseline's success and env steps to match, per seed."""
    if "online_steps_to_match" not in r:
        return "—"
    cell = ", ".join("not reached" if v is None else f"{v:,}" for v in r["online_steps_to_match"])
    cell += f" (of {', '.join('—' if v is None else f'{v:,}' for v in r['online_env_steps'])})"
    return f"{percent(r['online_success_rate'])} · {cell}" if "online_success_rate" in r else cell


def _skill_line(skill: str, r: dict[str, Any]) -> str:
    """One skill's row of the results table."""
    tuned, diff = "—", "—"
    if "finetuned" in r:
        d = r["difference"]
        tuned = interval(r["finetuned"])
        diff = f"{100 * d['value']:+.0f} pts [{100 * d['ci_low']:+.0f}, {100 * d['ci_high']:+.0f}]"
        if "seed_sd" in d:
            diff += f" (sd over seeds {100 * d['seed_sd']:.0f})"
    imagined, at_eval = "—", "—"
    if "imagined_success_rate" in r:
        imagined = f"{percent(r['imagined_success_rate']['first'])} → {percent(r['imagined_success_rate']['last'])}"
    if "imagined_at_eval" in r:
        at_eval = " → ".join(percent(r["imagined_at_eval"][k]) for k in ("base", "finetuned")
                             if k in r["imagined_at_eval"])
    return f"| {skill} | {interval(r['base'])} | {tuned} | {diff} | {imagined} | {at_eval} | {_online_cell(r)} |"


def _mean_line(summary: dict[str, Any]) -> str:
    """The mean row of the results table: means over skills, the pooled difference interval, the seed spread."""
    online = f" {percent(summary['mean_online_success_rate'])}" if "mean_online_success_rate" in summary else ""
    tuned, diff = "—", "—"
    if "mean_finetuned" in summary:
        lo, hi = summary["pooled_difference_ci"]
        tuned = percent(summary["mean_finetuned"])
        diff = f"{100 * summary['mean_difference']:+.0f} pts [{100 * lo:+.0f}, {100 * hi:+.0f}] (pooled)"
        if "mean_difference_seed_sd" in summary:
            diff += f", sd over seeds {100 * summary['mean_difference_seed_sd']:.0f}"
    return f"| **mean** | {percent(summary['mean_base'])} | {tuned} | {diff} | | |{online} |"


def markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table."""
    seeds = next(iter(summary["skills"].values()))["seeds"]
    lines = [f"Seeds {seeds}: each skill pools the evaluation episodes of every seed.", "",
             "| skill | base | fine-tuned | difference (95% CI) | imagined success in fine-tuning (first → last) "
             "| imagined success from the evaluation starts (base → fine-tuned) "
             "| online DPPO (real simulator, oracle reward): success · env steps to match the fine-tuned |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [_skill_line(skill, r) for skill, r in summary["skills"].items()]
    lines.append(_mean_line(summary))
    dynamics = sorted({r["imagination_dynamics"] for r in summary["skills"].values() if "imagination_dynamics" in r})
    if dynamics:
        names = {"state": "the state dynamics MLP, its frames filtered by the world model",
                 "rssm": "the world model's prior"}
        lines += ["", "Imagination in this table (fine-tuning's and the evaluation's) steps with "
                  + " and ".join(names.get(d, d) for d in dynamics) + " (imagination.dynamics)."]
    if any("modes" in r for r in summary["skills"].values()):
        lines += ["", *mode_lines(summary)]
    if "gate" in summary:
        g = summary["gate"]

        def cell(v: Any) -> str:
            return "—" if v is None else f"{v:.2f}"

        lines += ["", "The fidelity gate, before fine-tuning (validation starts, the base's real episodes replayed in "
                  f"imagination): P(imagined success | real failure) {cell(g['replay_given_real_failure'])}, "
                  f"P(imagined success | real success) {cell(g['replay_given_real_success'])}; one chunk ahead, "
                  f"the end effector is {cell(g['ee_error_free_cm'])} cm off in free space and "
                  f"{cell(g['ee_error_contact_cm'])} cm at contact; imagination orders {g['pairs_agree']} of "
                  f"{g['pairs']} policy pairs (base vs action noise) as reality does (data/metrics/gate.json)."]
    return "\n".join(lines) + "\n"


def mode_lines(summary: dict[str, Any]) -> list[str]:
    """The mode-coverage table: each strategy's share in the demos and among each policy's successful episodes."""
    def shares(block: dict[str, float | None], modes: list[str]) -> str:  # in the order of `modes` (JSON sorts keys)
        return " / ".join("—" if block[k] is None else percent(block[k]) for k in modes)

    def policy(m: dict[str, Any], name: str) -> str:
        if name not in m:
            return "—"
        p = m[name]
        between = "" if p["between"] is None else f", {percent(p['between'])} between"
        return f"{shares(p['share'], m['modes'])}{between} (of {p['rollouts']})"

    lines = ["Mode coverage: which of the expert's two strategies the successful evaluation episodes followed "
             "(recognised from the observations by diwa.evaluation.modes; 'between' fits neither), beside the "
             "strategies the demos recorded:", "",
             "| skill | strategies | demos | base | fine-tuned | recogniser accuracy on the demos |",
             "| --- | --- | --- | --- | --- | --- |"]
    for skill, r in summary["skills"].items():
        if "modes" not in r:
            continue
        m = r["modes"]
        accuracy = "—" if m["accuracy"] is None else percent(m["accuracy"])
        lines.append(f"| {skill} | {' / '.join(m['modes'])} | {shares(m['demo_share'], m['modes'])} "
                     f"| {policy(m, 'base')} | {policy(m, 'finetuned')} | {accuracy} |")
    return lines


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
    """Pool every skill's metrics files into data/report/ (table, JSON, plots) and log them to MLflow."""
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["demos", "tracking"], args.overrides)
    root = repo_root()
    rows = {skill: skill_row(root, skill, params.seeds) for skill in params.demos.skills}
    summary = summarise(rows)
    world_model = read_metrics(root, paths.metrics("world_model"), "train_world_model")
    if world_model is not None:
        summary["world_model_val_loss"] = require_keys(world_model, ["val_loss"], paths.metrics("world_model"),
                                                   "train_world_model")["val_loss"]
    gate = read_metrics(root, paths.metrics("gate"), "gate")
    if gate is not None:
        summary["gate"] = require_keys(gate, ["pooled"], paths.metrics("gate"), "gate")["pooled"]
    with stage_run("report", repo_root=root, cfg=params.tracking, params={"skills": params.demos.skills,
                                                                               "seeds": params.seeds}) as run:
        write_json(root / paths.REPORT_JSON, summary)
        table = markdown(summary)
        write_text(root / paths.REPORT_MD, table)
        save_figure(_success_plot(summary), root / SUCCESS_PLOT)
        save_figure(_imagined_plot(summary), root / IMAGINED_PLOT)
        for path in (SUCCESS_PLOT, IMAGINED_PLOT, paths.REPORT_MD, paths.REPORT_JSON):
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

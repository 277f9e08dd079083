"""Stage gate: the fidelity gate pooled over skills and seeds → data/metrics/gate.json (a DVC metric, an MLflow run).

Reads every diagnose_imagination JSON (data/metrics/gate/<skill>/seed<N>.json for demos.skills x seeds) and
writes the means of its rates and the sums of its policy-pair counts, with the issue's targets beside
them, so `dvc exp show` and `diwa compare` rank imagination variants before any fine-tuning.
"""
from __future__ import annotations

from typing import Any, Sequence

from diwa import paths
from diwa.config import load_stage_params
from diwa.errors import DataError
from diwa.evaluation.gate import pooled
from diwa.tracking import stage_run
from stages.common import parse_args, read_metrics, repo_root, run_main, write_json

# What a world model fine-tuning can trust reaches (the headline issue's bar), as (metric, direction, value).
TARGETS = (("replay_given_real_failure", "<=", 0.25), ("replay_given_real_success", ">=", 0.85))


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["demos", "tracking"], args.overrides)
    root = repo_root()
    runs: dict[str, Any] = {}
    for skill in params.demos.skills:
        for seed in params.seeds:
            key = paths.run_key(skill, seed)
            stage = f"diagnose_imagination@{skill}-{seed}"
            data = read_metrics(root, paths.metrics("gate", key), stage)
            if data is None:
                raise DataError(f"{paths.metrics('gate', key)}: missing (run stage {stage})")
            runs[key] = data
    gate = pooled(runs)
    met = {name: gate[name] is not None and (gate[name] <= value if op == "<=" else gate[name] >= value)
           for name, op, value in TARGETS}
    out = {"pooled": gate, "targets": {name: f"{op} {value}" for name, op, value in TARGETS}, "targets_met": met,
           "per_run": {key: {"real": r["real"]["success_rate"], "replay": r["replay"], "ordering": r["ordering"]}
                       for key, r in runs.items()}}
    with stage_run("gate", repo_root=root, cfg=params.tracking, params={"seeds": params.seeds}) as run:
        run.log_metrics(gate)
        write_json(root / paths.metrics("gate"), out)
    print("gate: " + ", ".join(f"{k} {gate[k]:.3f}" for k in ("replay_given_real_failure", "replay_given_real_success")
                                if gate[k] is not None)
          + f", pairs {gate['pairs_agree']}/{gate['pairs']}, picks {gate['picks_real_best']}/{gate['skills']}")


if __name__ == "__main__":
    run_main(main)

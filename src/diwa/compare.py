"""Pipeline runs from MLflow side by side, and policies in the MLflow model registry.

A *pipeline run* is every MLflow run sharing the tag `diwa.pipeline_run_id`: the stage runs
(`collect_play`, `collect_demos@open_drawer`, ...) and, when the Prefect flow ran it, the parent
run `pipeline` that holds the whole params.yaml and a snapshot of every DVC metrics file.
Metric columns are named `<stage>[@item]/<metric>`, e.g. `collect_demos@open_drawer/expert_success_rate`.
By default a comparison shows the headline ones only (the report's success, the fidelity gate, the
world model's validation loss); `all_metrics` or metric globs choose among every column.
"""
from __future__ import annotations

import csv
import fnmatch
import io
import json
import math
import posixpath
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from diwa.errors import DiwaError

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run

RUN_KIND_TAG = "diwa.run_kind"          # "pipeline" on the flow's parent run
PIPELINE_KIND = "pipeline"
PIPELINE_ID_TAG = "diwa.pipeline_run_id"
STAGE_TAG = "diwa.stage"
SUCCESS_TAG = "diwa.success_rate"
CODE_VERSION_TAG = "diwa.code_version"
ARTIFACT_TAG = "diwa.artifact_path"
CHAMPION = "champion"
_PAGE = 1000
# The headline columns: what the report stage logs (report/mean_*, report/<skill>/<policy>), the same
# per-skill numbers in the parent's snapshot of data/report/summary.json (a flow run whose report DVC
# skipped has only these), the evaluate stages' real success per seed (shown for skills no report
# covers) and the world model's validation loss.
REPORT_MEANS = ("report/mean_base", "report/mean_finetuned", "report/mean_difference")
WORLD_MODEL_LOSS = "train_world_model/val_loss"
# The fidelity gate (stage gate): how far imagination can be trusted, known before any fine-tuning.
GATE = ("gate/replay_given_real_failure", "gate/replay_given_real_success", "gate/pairs_agree")
POLICIES = ("base", "finetuned")
_REPORT_SKILL = re.compile(r"report/(?P<skill>[^/]+)/(?P<policy>base|finetuned)")
_SNAPSHOT_SKILL = re.compile(r"report/skills/(?P<skill>[^/]+)/(?P<policy>base|finetuned)/success_rate")
_EVALUATE = re.compile(r"evaluate@(?P<skill>[^/]+)-(?P<seed>\d+)/(?P<policy>base|finetuned)/success_rate")


class CompareError(DiwaError):
    """A bad experiment name, filter, sort metric or registry request."""


def snapshot_key(stage: str, metric: str) -> str:
    """The parent run's MLflow key of a stage metric: MLflow forbids '@', so `a@b/m` is stored as `a:b/m`."""
    return f"{stage.replace('@', ':', 1)}/{metric}"


def column_of(snapshot: str) -> str:
    """The column name of a parent-run metric key (`a:b/m` -> `a@b/m`; DVC stage names have no ':')."""
    head, sep, rest = snapshot.partition("/")
    return f"{head.replace(':', '@', 1)}{sep}{rest}"


@dataclass
class PipelineRun:
    """One pipeline run: merged params and `<stage>/<metric>` metrics of its MLflow runs."""

    pipeline_run_id: str
    start_time: int  # ms since the epoch, of its earliest run
    status: str
    git_commit: str = ""
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    stages: list[str] = field(default_factory=list)


def _stage_column(run: Run) -> str:
    return run.info.run_name or run.data.tags.get(STAGE_TAG, run.info.run_id)


def _merge(group: list[Run]) -> PipelineRun:
    parents = [r for r in group if r.data.tags.get(RUN_KIND_TAG) == PIPELINE_KIND]
    # A retried stage has several runs: a FINISHED one wins over failures, a later one over an earlier.
    children = sorted((r for r in group if STAGE_TAG in r.data.tags),
                      key=lambda r: (r.info.status == "FINISHED", r.info.start_time or 0))
    first = min(group, key=lambda r: r.info.start_time or 0)
    merged = PipelineRun(pipeline_run_id=first.data.tags[PIPELINE_ID_TAG], start_time=first.info.start_time or 0,
                         status="FINISHED", git_commit=first.data.tags.get("diwa.git_commit", ""))
    for parent in parents:
        merged.params.update(parent.data.params)
        merged.metrics.update({column_of(k): v for k, v in parent.data.metrics.items()})
        merged.status = parent.info.status
    final: dict[str, str] = {}
    for run in children:
        column = _stage_column(run)
        merged.params.update(run.data.params)
        merged.metrics.update({f"{column}/{k}": v for k, v in run.data.metrics.items()})
        final[column] = run.info.status
    merged.stages = sorted(final)
    if not parents:
        bad = [s for s in final.values() if s != "FINISHED"]
        merged.status = bad[0] if bad else "FINISHED"
    return merged


def search_pipeline_runs(client: MlflowClient, experiment: str, filter_string: str = "",
                         max_runs: int = 10_000) -> list[PipelineRun]:
    """Group the experiment's MLflow runs matching `filter_string` by pipeline run, newest first."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = ", ".join(sorted(e.name for e in client.search_experiments())) or "none"
        raise CompareError(f"no MLflow experiment named {experiment!r} (experiments: {names})")
    runs: list[Run] = []
    token = None
    try:
        while len(runs) < max_runs:
            page = client.search_runs([exp.experiment_id], filter_string, max_results=_PAGE, page_token=token,
                                      order_by=["attributes.start_time DESC"])
            runs.extend(page)
            token = page.token
            if not token:
                break
    except MlflowException as err:
        raise CompareError(f"--filter {filter_string!r}: {err.message.splitlines()[0]}") from None
    groups: dict[str, list[Run]] = {}
    for run in runs:
        pid = run.data.tags.get(PIPELINE_ID_TAG)
        if pid:
            groups.setdefault(pid, []).append(run)
    return sorted((_merge(g) for g in groups.values()), key=lambda p: p.start_time, reverse=True)


@dataclass
class Comparison:
    """Runs in display order with the param and metric columns to show."""

    runs: list[PipelineRun]
    param_columns: list[str]
    metric_columns: list[str]
    derived: dict[str, dict[str, float]] = field(default_factory=dict)  # column -> run id -> value
    sort_column: str | None = None
    hidden: int = 0  # metric columns the runs have but the comparison does not show

    def value(self, run: PipelineRun, column: str) -> Any:
        """A run's value in a param or metric column (None when it has none)."""
        if column in self.derived:
            return self.derived[column].get(run.pipeline_run_id)
        return run.params.get(column, run.metrics.get(column))

    def records(self) -> list[dict[str, Any]]:
        """One dict per run: run_id, start_time (ISO, UTC), status, git_commit, params, metrics."""
        out = []
        for run in self.runs:
            rec: dict[str, Any] = {"run_id": run.pipeline_run_id, "start_time": iso_time(run.start_time),
                                   "status": run.status, "git_commit": run.git_commit}
            rec.update({c: self.value(run, c) for c in [*self.param_columns, *self.metric_columns]})
            out.append(rec)
        return out


def iso_time(ms: int) -> str:
    """Milliseconds since the epoch as an ISO 8601 UTC time to the second."""
    return datetime.fromtimestamp(ms / 1000, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _differing(runs: Sequence[PipelineRun]) -> list[str]:
    """Params with more than one value among the runs that logged them (a run without a flow parent
    logs only its stages' sections, and a missing value is not a difference)."""
    keys = sorted({k for r in runs for k in r.params})
    return [k for k in keys if len({r.params[k] for r in runs if k in r.params}) > 1]


def _sort_column(runs: Sequence[PipelineRun], sort: str) -> tuple[str, dict[str, float]]:
    """The column to sort by: an exact metric column, or the mean of every `*/<sort>` column."""
    columns = {c for r in runs for c in r.metrics}
    if sort in columns:
        return sort, {}
    suffix = f"/{sort}"
    means: dict[str, float] = {}
    for run in runs:
        values = [v for c, v in run.metrics.items() if c.endswith(suffix)]
        if values:
            means[run.pipeline_run_id] = sum(values) / len(values)
    if not means:
        short = sorted({c.rsplit("/", 1)[-1] for c in columns})
        raise CompareError(f"--sort {sort!r}: no such metric (metrics: {', '.join(short) or 'none'}; "
                           f"or a full column such as {next(iter(sorted(columns)), 'collect_play/frames')!r})")
    return f"mean/{sort}", {f"mean/{sort}": means}


def headline(runs: Sequence[PipelineRun]) -> tuple[list[str], dict[str, dict[str, float]]]:
    """The default metric columns, and the values of the per-skill report columns (from either name they have)."""
    columns = {c for r in runs for c in r.metrics}
    report: dict[str, dict[str, float]] = {}
    for pattern in (_REPORT_SKILL, _SNAPSHOT_SKILL):  # the stage's own name first, the snapshot's as a fallback
        for run in runs:
            for column, value in run.metrics.items():
                if match := pattern.fullmatch(column):
                    name = f"report/{match['skill']}/{match['policy']}"
                    report.setdefault(name, {}).setdefault(run.pipeline_run_id, value)
    reported = {c.split("/")[1] for c in report}
    evaluated = sorted((m["skill"], int(m["seed"]), POLICIES.index(m["policy"]), c) for c in columns
                       if (m := _EVALUATE.fullmatch(c)) and m["skill"] not in reported)
    chosen = [*(c for c in REPORT_MEANS if c in columns),
              *(f"report/{s}/{p}" for s in sorted(reported) for p in POLICIES if f"report/{s}/{p}" in report),
              *(c for *_, c in evaluated), *(c for c in GATE if c in columns),
              *([WORLD_MODEL_LOSS] if WORLD_MODEL_LOSS in columns else [])]
    return chosen, report


def compare(runs: Sequence[PipelineRun], sort: str | None = None, ascending: bool = False,
            metrics: Sequence[str] = (), all_params: bool = False, limit: int | None = None,
            all_metrics: bool = False) -> Comparison:
    """Choose columns (params that differ; headline, all or glob-matched metrics) and order runs by `sort`."""
    runs = list(runs)
    derived: dict[str, dict[str, float]] = {}
    column = None
    if sort:
        column, derived = _sort_column(runs, sort)
        values = derived.get(column) or {r.pipeline_run_id: r.metrics[column] for r in runs if column in r.metrics}
        missing = [r for r in runs if r.pipeline_run_id not in values or math.isnan(values[r.pipeline_run_id])]
        present = [r for r in runs if r not in missing]
        present.sort(key=lambda r: values[r.pipeline_run_id], reverse=not ascending)
        runs = present + missing  # runs without the metric go last either way
    if limit is not None:
        runs = runs[:limit]
    every = sorted({c for r in runs for c in r.metrics})
    if metrics or all_metrics:
        chosen = [c for c in every if all_metrics or any(fnmatch.fnmatchcase(c, g) for g in metrics)]
    else:
        chosen, report = headline(runs)
        derived.update({c: v for c, v in report.items() if c in chosen})
    metric_columns = [*([column] if column and column not in chosen else []), *chosen]
    param_columns = sorted({k for r in runs for k in r.params}) if all_params else _differing(runs)
    hidden = len(set(every) - set(metric_columns))
    return Comparison(runs, param_columns, metric_columns, derived, sort_column=column, hidden=hidden)


def to_csv(comparison: Comparison) -> str:
    """The comparison as CSV, one row per run."""
    records = comparison.records()
    buf = io.StringIO()
    fields = ["run_id", "start_time", "status", "git_commit", *comparison.param_columns, *comparison.metric_columns]
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(records)
    return buf.getvalue()


def to_json(comparison: Comparison) -> str:
    """The comparison as a JSON list of records, one per run."""
    return json.dumps(comparison.records(), indent=2)


# ---------------------------------------------------------------- model registry


@dataclass(frozen=True)
class PolicyVersion:
    """A registered policy version and whether it became (or stayed below) the champion."""

    name: str
    version: str
    success_rate: float
    champion: bool
    previous_champion: str | None
    previous_success_rate: float | None


def _champion(client: MlflowClient, name: str, alias: str) -> Any:
    from mlflow.exceptions import MlflowException

    try:
        return client.get_model_version_by_alias(name, alias)
    except MlflowException:
        return None


def register_policy(client: MlflowClient, *, run_id: str, artifact_path: str, name: str, success_rate: float,
                    code_version: str, tags: Mapping[str, str] | None = None, alias: str = CHAMPION) -> PolicyVersion:
    """Register a run's state-dict artifact as a new version of `name`; alias it `champion` if it wins.

    The version is the state dict file plus the code version (a git commit) that can load it, not a
    torch.export graph (that would lose the sampler). It becomes the champion when there is none or
    when `success_rate` (its evaluation success) is strictly higher than the current champion's.
    An artifact that is unreadable or holds a NaN/Inf tensor is refused.
    """
    import tempfile

    from mlflow.exceptions import MlflowException

    from diwa.guards import CheckpointError, find_nonfinite_tensor, read_checkpoint

    if not 0.0 <= success_rate <= 1.0:
        raise CompareError(f"success_rate: must be in [0, 1], got {success_rate}")
    try:
        run = client.get_run(run_id)
    except MlflowException:
        raise CompareError(f"no MLflow run {run_id!r}") from None
    folder = posixpath.dirname(artifact_path)
    if artifact_path not in {f.path for f in client.list_artifacts(run_id, folder or None)}:
        raise CompareError(f"run {run_id} has no artifact {artifact_path!r}")
    with tempfile.TemporaryDirectory() as tmp:
        try:
            found = find_nonfinite_tensor(read_checkpoint(client.download_artifacts(run_id, artifact_path, tmp)))
        except CheckpointError as err:
            raise CompareError(f"run {run_id} artifact {artifact_path!r}: {str(err).split(': ', 1)[-1]}; "
                               "not registered") from None
    if found:
        raise CompareError(f"run {run_id} artifact {artifact_path!r} holds non-finite weights ({found}); "
                           "not registered")
    try:
        client.create_registered_model(name, description="diwa diffusion policy (state dict)")
    except MlflowException as err:
        if err.error_code != "RESOURCE_ALREADY_EXISTS":
            raise
    previous = _champion(client, name, alias)
    version_tags = {SUCCESS_TAG: f"{success_rate:.6g}", CODE_VERSION_TAG: code_version,
                    ARTIFACT_TAG: artifact_path, "diwa.format": "torch_state_dict", **(tags or {})}
    mv = client.create_model_version(name, source=f"{run.info.artifact_uri}/{artifact_path}", run_id=run_id,
                                     tags=version_tags)
    prev_rate = float(previous.tags.get(SUCCESS_TAG, "nan")) if previous is not None else None
    wins = previous is None or prev_rate is None or math.isnan(prev_rate) or success_rate > prev_rate
    if wins:
        client.set_registered_model_alias(name, alias, mv.version)
    return PolicyVersion(name=name, version=str(mv.version), success_rate=success_rate, champion=wins,
                         previous_champion=str(previous.version) if previous is not None else None,
                         previous_success_rate=prev_rate)


def load_policy_state_dict(client: MlflowClient, name: str, alias: str = CHAMPION) -> tuple[dict[str, Any], Any]:
    """Download the state dict of `name@alias` (weights only) and return it with its model version."""
    import tempfile

    import torch

    mv = _champion(client, name, alias)
    if mv is None:
        raise CompareError(f"registered model {name!r} has no version with alias {alias!r}")
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(mv.run_id, mv.tags[ARTIFACT_TAG], tmp)
        return torch.load(path, map_location="cpu", weights_only=True), mv

"""The MLflow parent run of one flow run: created before the stages, closed with a snapshot after them."""
from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from diwa.compare import PIPELINE_ID_TAG, PIPELINE_KIND, RUN_KIND_TAG, snapshot_key
from diwa.config import TrackingConfig
from diwa.tracking import (StageRun, close_stale_runs, flatten, git_commit, init_store, open_store, process_tags,
                           tracking_uri)
from pipelines.dag import DagStage

if TYPE_CHECKING:
    from mlflow import MlflowClient

FINGERPRINT_TAG = "diwa.data_fingerprint"
OUTCOMES_TAG = "diwa.stage_outcomes"
PIPELINE_METRIC_PREFIX = "pipeline"   # pipeline/wall_time_s, pipeline/stages_ran, ...
STAGE_METRIC_PREFIX = "stage"         # stage/<name>/wall_s, cpu_s, max_rss_mb: each stage that ran


def tracking_config(root: Path) -> TrackingConfig:
    """The `tracking` section of the repository's params.yaml (defaults when there is none)."""
    from diwa.config import load_section

    params = root / "params.yaml"
    if params.exists() and "tracking" in (yaml.safe_load(params.read_text()) or {}):
        return load_section(params, "tracking")
    return TrackingConfig()


def metrics_snapshot(root: Path, dag: Sequence[DagStage]) -> dict[str, float]:
    """Every numeric value in the stages' DVC metrics files, keyed `stage:item/metric/sub`."""
    out: dict[str, float] = {}
    for stage in dag:
        short = stage.bare_name
        for rel in stage.metrics:
            path = root / rel
            if path.suffix != ".json" or not path.exists():
                continue
            try:
                data = json.loads(path.read_text())
            except json.JSONDecodeError:
                continue
            for key, value in flatten(data, sep="/").items():
                if isinstance(value, (int, float)):
                    out[snapshot_key(short, key)] = float(value)
    return out


@dataclass
class ParentRun:
    """An open MLflow parent run; `env` is what the stage processes need to become its children."""

    client: MlflowClient
    run_id: str
    experiment_id: str
    pipeline_run_id: str
    started: float

    @property
    def env(self) -> dict[str, str]:
        """Environment variables that diwa.tracking.stage_run reads in each stage process."""
        return {"DIWA_PARENT_RUN_ID": self.run_id, "DIWA_PIPELINE_RUN_ID": self.pipeline_run_id}


def tracking_client(root: Path, cfg: TrackingConfig) -> tuple[MlflowClient, str]:
    """An MlflowClient on the repo's tracking store and the experiment's id (both created if missing)."""
    experiment_id = init_store(root, cfg)  # creates/migrates the store under its lock, before stages run in parallel
    return open_store(tracking_uri(root, cfg.tracking_uri)), experiment_id


def start_parent_run(root: Path, cfg: TrackingConfig, pipeline_run_id: str, tags: Mapping[str, str]) -> ParentRun:
    """Initialise the tracking store and open the run `pipeline` that every stage run becomes a child of.

    Parent runs left RUNNING by a flow process that is gone (killed) are marked KILLED first.
    """
    client, experiment_id = tracking_client(root, cfg)
    close_stale_runs(client, experiment_id, {RUN_KIND_TAG: PIPELINE_KIND})
    all_tags = {**process_tags(), RUN_KIND_TAG: PIPELINE_KIND, PIPELINE_ID_TAG: pipeline_run_id,
                "diwa.git_commit": git_commit(root), **tags}
    run = client.create_run(experiment_id, run_name="pipeline", tags=all_tags)
    return ParentRun(client, run.info.run_id, experiment_id, pipeline_run_id, time.perf_counter())


def stage_cost_metrics(costs: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """`stage/<name>/<cost>` metrics, '@' of a foreach stage as '.' (MLflow's metric names forbid it)."""
    return {f"{STAGE_METRIC_PREFIX}/{name.replace('@', '.')}/{key}": value
            for name, cost in costs.items() for key, value in cost.items()}


def finish_parent_run(parent: ParentRun, root: Path, dag: Sequence[DagStage], outcomes: Mapping[str, str],
                      fingerprint: str | None, status: str,
                      costs: Mapping[str, Mapping[str, float]] | None = None) -> None:
    """Log params.yaml, the metrics snapshot, stage outcomes and costs, the data fingerprint; close the run."""
    try:
        handle = StageRun(parent.client, parent.run_id)
        params_file = root / "params.yaml"
        if params_file.exists():
            handle.log_params(yaml.safe_load(params_file.read_text()) or {})
        counts: dict[str, Any] = {f"stages_{o.replace(' ', '_')}": 0 for o in ("ran", "skipped", "restored",
                                                                                "failed", "not run")}
        for outcome in outcomes.values():
            counts[f"stages_{outcome.replace(' ', '_')}"] += 1
        pipeline = {"wall_time_s": time.perf_counter() - parent.started, **counts}
        handle.log_metrics({**metrics_snapshot(root, dag), **stage_cost_metrics(costs or {}),
                            **{f"{PIPELINE_METRIC_PREFIX}/{k}": v for k, v in pipeline.items()}})
        parent.client.set_tag(parent.run_id, OUTCOMES_TAG, json.dumps(dict(outcomes), sort_keys=True)[:5000])
        if fingerprint:
            parent.client.set_tag(parent.run_id, FINGERPRINT_TAG, fingerprint)
    finally:
        parent.client.set_terminated(parent.run_id, status=status)


def last_fingerprint(root: Path, cfg: TrackingConfig) -> str | None:
    """The data fingerprint recorded by the latest pipeline run (any final status), or None."""
    client, experiment_id = tracking_client(root, cfg)
    runs = client.search_runs([experiment_id], f"tags.`{RUN_KIND_TAG}` = '{PIPELINE_KIND}'",
                              order_by=["attributes.start_time DESC"], max_results=20)
    for run in runs:
        if FINGERPRINT_TAG in run.data.tags:
            return run.data.tags[FINGERPRINT_TAG]
    return None

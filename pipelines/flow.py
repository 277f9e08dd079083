"""The Prefect flow over the DVC DAG: each stage is a task running `dvc repro --single-item <stage>`.

  python -m pipelines.flow [--stages NAME ...] [--params-set KEY=VALUE ...]
                           [--task-runner threads|dask] [--max-workers N] [--dask-address tcp://HOST:8786]

Without --stages it runs the default pipeline, dvc.yaml (what plain `dvc repro` runs); `--stages
language/dvc.yaml` runs the language pipeline and whatever it reads from upstream.
DVC decides what is out of date (an unchanged stage prints "Stage ... didn't change, skipping");
Prefect orders the stages, runs independent ones in parallel, retries failures with backoff and
keeps every stage's output in the flow run's logs. One MLflow parent run per flow run.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import logging
import os
import sys
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from prefect import Flow, flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture
from prefect.runtime import flow_run as flow_run_ctx
from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner

from diwa.atomic_files import sweep_stale_temporaries
from diwa.config import TrackingConfig
from diwa.errors import DiwaError
from pipelines.dag import (DagStage, changed_stages, critical_path_s, data_fingerprint, find_root, load_dag,
                           prune_lockfiles, select_stages)
from pipelines.lifeline import start_ephemeral_api
from pipelines.params import apply_params_set
from pipelines import prefork
from pipelines.runs import finish_parent_run, last_fingerprint, start_parent_run, tracking_config
from pipelines.stage import Outcome, run_stage_process

FLOW_NAME = "diwa-pipeline"
LOCK_FILE = ".dvc/tmp/diwa-flow.lock"
TASK_RUNNERS = ("threads", "dask")


POLL_S = 0.2  # how often the flow looks for finished stages


class PipelineFailed(RuntimeError):
    """One or more stages failed; the message names them with their last output lines."""


@contextlib.contextmanager
def flow_lock(root: Path, wait: bool = True) -> Iterator[bool]:
    """Hold the repository's flow lock (one flow run per checkout); yields False if busy and not waiting."""
    path = root / LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def backoff(retries: int, first_delay_s: float) -> list[float]:
    """Retry delays that double: first_delay_s, 2*first_delay_s, ... (one per retry)."""
    return [first_delay_s * 2 ** i for i in range(retries)]


@task(name="dvc-stage", task_run_name="{name}", cache_policy=NO_CACHE, persist_result=False)
def run_stage(name: str, root: str, extra_env: dict[str, str]) -> dict[str, Any]:
    """Reproduce one DVC stage (DVC skips it when up to date); return StageResult.as_dict()."""
    logger = get_run_logger()
    result = run_stage_process(name, Path(root), extra_env, logger.info)
    if result.outcome == Outcome.RAN:
        logger.info("stage %s: %.1f s wall, %.1f s CPU, %.0f MB peak", name, result.wall_s, result.cpu_s,
                    result.max_rss_mb)
    return result.as_dict()


def _outcome(future: PrefectFuture[Any]) -> tuple[str, str]:
    state = future.state
    if state.is_completed():
        return future.result()["outcome"], ""
    if state.is_failed() or state.is_crashed():
        err = future.result(raise_on_failure=False)
        return Outcome.FAILED.value, str(err) if isinstance(err, BaseException) else (state.message or state.name)
    return Outcome.NOT_RUN.value, state.message or state.name


def may_run(dag: Sequence[DagStage], changed: set[str] | None) -> set[str]:
    """Stages that need `dvc repro`: the changed ones and everything downstream of them (all if unknown)."""
    if changed is None:
        return {s.name for s in dag}
    out: set[str] = set()
    for stage in dag:  # dependency order: upstream stages are decided first
        if stage.name in changed or any(u in out for u in stage.upstream):
            out.add(stage.name)
    return out


def run_dag(dag: Sequence[DagStage], root: Path, extra_env: dict[str, str], retries: int,
            retry_delay_s: float, slots: int | None = None,
            ) -> tuple[dict[str, str], dict[str, str], dict[str, dict[str, float]]]:
    """Run every stage after its upstream stages; return stage -> outcome, -> error message, -> costs.

    A stage is submitted only once its upstream stages are done, at most `slots` at a time (None: no
    limit, e.g. a Dask cluster queues them), the one with the longest chain of expected seconds after
    it first (`critical_path_s`: dvc.yaml's meta.cost_s). So no worker sits waiting on an upstream
    stage while a ready one could run, and long chains (world model -> fine-tuning, the planner) start
    early instead of in dvc.yaml's order. A stage whose upstream failed is `not run`.

    One in-process DVC check first (about a second) spares a `dvc repro` process (about two seconds
    each), and a Prefect task, for every stage that is up to date with nothing upstream of it to run; the others run
    `dvc repro --single-item`, which checks again and may still skip them. A stage DVC always finds
    changed (always_changed: env_info, which reads files outside the repo) with nothing upstream runs
    before that check, so that only what its new output changes counts as changed downstream.
    The costs (StageResult's wall_s, cpu_s, max_rss_mb) are there for the stages whose command ran.
    """
    stage_task = run_stage.with_options(retries=retries, retry_delay_seconds=backoff(retries, retry_delay_s))
    futures: dict[str, PrefectFuture[Any]] = {}
    for stage in dag:
        if stage.always_changed and not stage.upstream:
            futures[stage.name] = stage_task.submit(stage.name, str(root), extra_env)
    for future in futures.values():
        future.wait()
    changed = changed_stages(root, [s.name for s in dag if s.name not in futures])
    to_run = may_run(dag, None if changed is None else changed | {n for n, f in futures.items()
                                                                   if not f.state.is_completed()})
    rank = critical_path_s(dag)
    in_dag = {s.name for s in dag}
    waiting = sorted((s for s in dag if s.name not in futures), key=lambda s: -rank[s.name])
    running: set[str] = set()
    blocked: set[str] = set()  # an upstream stage failed or was not run: `not run`
    ok = {n for n, f in futures.items() if f.state.is_completed()}
    logger = get_run_logger()
    while waiting or running:
        for name in [n for n in running if _done(futures[n])]:
            running.discard(name)
            futures[name].wait()
            if futures[name].state.is_completed():
                ok.add(name)
        for stage in list(waiting):
            ups = [u for u in stage.upstream if u in in_dag]
            failed = [u for u in ups if u in blocked or (u in futures and u not in running and u not in ok)]
            if failed:
                logger.info("Stage '%s' not run: upstream stage %s did not complete", stage.name, failed[0])
                blocked.add(stage.name)
                waiting.remove(stage)
            elif stage.name not in to_run:
                logger.info("Stage '%s' didn't change, skipping (DVC's check at the start of the flow run)", stage.name)
                ok.add(stage.name)  # no task, no process
                waiting.remove(stage)
            elif all(u in ok for u in ups) and (slots is None or len(running) < slots):
                futures[stage.name] = stage_task.submit(stage.name, str(root), extra_env)
                running.add(stage.name)
                waiting.remove(stage)
        if running:
            time.sleep(POLL_S)
    outcomes, errors, costs = {}, {}, {}
    for stage in dag:
        name = stage.name
        if name in blocked:
            outcomes[name] = Outcome.NOT_RUN.value
            continue
        if name not in futures:  # up to date by the check above, nothing upstream to run
            outcomes[name] = Outcome.SKIPPED.value
            continue
        outcomes[name], message = _outcome(futures[name])
        if outcomes[name] == Outcome.FAILED.value:
            errors[name] = message
        elif outcomes[name] == Outcome.RAN.value:
            costs[name] = {k: v for k, v in futures[name].result().items() if k != "outcome"}
    return outcomes, errors, costs


def _done(future: PrefectFuture[Any]) -> bool:
    """Whether a submitted stage has finished, without asking the Prefect API (the runner's own future)."""
    wrapped = getattr(future, "wrapped_future", None)
    return wrapped.done() if wrapped is not None else future.state.is_final()


def _slots() -> int | None:
    """How many stages the flow's task runner runs at once: a thread pool's size, else None (its own queue)."""
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    runner = ctx.task_runner if ctx is not None else None
    workers = getattr(runner, "_max_workers", None) if isinstance(runner, ThreadPoolTaskRunner) else None
    return workers if isinstance(workers, int) and workers < sys.maxsize else None  # maxsize: Prefect's "no limit"


def _has_new_data(root: Path, cfg: TrackingConfig) -> bool:
    """Whether the data fingerprint differs from the one the last pipeline run recorded in MLflow."""
    logger = get_run_logger()
    current, last = data_fingerprint(root).digest, last_fingerprint(root, cfg)
    if current == last:
        logger.info("no new data: fingerprint %s is the one the last pipeline run recorded", current)
        return False
    logger.info("new data: fingerprint %s (last pipeline run recorded %s)", current, last)
    return True


def _run_tracked(root: Path, cfg: TrackingConfig, dag: Sequence[DagStage], selected: Sequence[DagStage],
                 params_set: Sequence[str], retries: int, retry_delay_s: float,
                 preforked: bool) -> tuple[dict[str, str], dict[str, str]]:
    """Run the selected stages as children of one MLflow parent run, closed even if the flow crashes.

    With `preforked`, stage commands run in forks of one stage server (pipelines/prefork.py), ~5 s of
    imports fewer each.
    """
    pipeline_run_id = os.environ.get("DIWA_PIPELINE_RUN_ID") or str(flow_run_ctx.id or uuid.uuid4()).replace("-", "")
    parent = start_parent_run(root, cfg, pipeline_run_id, {"diwa.prefect_flow_run_id": str(flow_run_ctx.id),
                                                           "diwa.params_set": " ".join(params_set)})
    outcomes: dict[str, str] = {}
    errors: dict[str, str] = {}
    costs: dict[str, dict[str, float]] = {}
    status = "FAILED"
    try:
        with prefork.stage_server(root, parent.env) if preforked else contextlib.nullcontext(parent.env) as env:
            outcomes, errors, costs = run_dag(selected, root, env, retries, retry_delay_s, _slots())
        status = "FAILED" if errors else "FINISHED"
    except KeyboardInterrupt:  # Ctrl-C
        status = "KILLED"
        raise
    finally:
        finish_parent_run(parent, root, dag, outcomes, data_fingerprint(root).digest, status, costs)
    return outcomes, errors


@flow(name=FLOW_NAME, task_runner=ThreadPoolTaskRunner(max_workers=os.cpu_count() or 2))
def pipeline(repo: str | None = None, stages: list[str] | None = None, params_set: list[str] | None = None,
             retries: int = 2, retry_delay_s: float = 5.0, only_if_new_data: bool = False,
             stage_server: bool = True) -> dict[str, str]:
    """Run the DVC DAG (or `stages` and their upstream stages); return stage -> ran/skipped/restored/...."""
    logger = get_run_logger()
    root = find_root(repo)
    with flow_lock(root, wait=not only_if_new_data) as locked:
        if not locked:
            logger.info("another pipeline run holds %s: skipping this new-data check", root / LOCK_FILE)
            return {}
        for stale in sweep_stale_temporaries(root / "data"):  # a killed stage's half-written file
            logger.info("removed %s (left by a process that is gone)", stale)
        cfg = tracking_config(root)
        if only_if_new_data and not _has_new_data(root, cfg):
            return {}
        if params_set:
            apply_params_set(root / "params.yaml", params_set)
            logger.warning("--params-set wrote %s into %s (kept after the run, like `dvc exp run -S`)",
                           " ".join(params_set), root / "params.yaml")
        dag = load_dag(root)
        for lock, gone in prune_lockfiles(root, dag).items():
            logger.info("%s: dropped %d entries of stages no pipeline file defines now (%s)", lock, len(gone),
                        ", ".join(gone[:3]) + (", ..." if len(gone) > 3 else ""))
        selected = select_stages(dag, stages)
        logger.info("%d stage(s): %s", len(selected), ", ".join(s.name for s in selected))
        outcomes, errors = _run_tracked(root, cfg, dag, selected, params_set or [], retries, retry_delay_s,
                                        stage_server)
        for name, outcome in outcomes.items():
            logger.info("%-40s %s", name, outcome)
        if errors:
            raise PipelineFailed(f"{len(errors)} stage(s) failed: " + "; ".join(f"{n}: {m}" for n, m in errors.items()))
        return outcomes


def make_task_runner(kind: str = "threads", max_workers: int | None = None,
                     dask_address: str | None = None) -> TaskRunner:
    """Threads (default), or Dask: a scheduler at `dask_address`, else a local cluster of `max_workers`."""
    if kind == "threads":
        if dask_address:
            raise DiwaError("--dask-address needs --task-runner dask")
        return ThreadPoolTaskRunner(max_workers=max_workers or os.cpu_count() or 2)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        logging.getLogger("distributed").setLevel(logging.WARNING)  # not every worker start and stop
        if dask_address:
            return DaskTaskRunner(address=dask_address)
        # Stages run as `dvc` subprocesses, so worker threads are enough: no worker processes to start.
        return DaskTaskRunner(cluster_kwargs={"n_workers": max_workers or 2, "threads_per_worker": 1,
                                              "processes": False, "dashboard_address": None})
    raise DiwaError(f"unknown task runner {kind!r} (choose from: {', '.join(TASK_RUNNERS)})")


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared by `python -m pipelines.flow` and `python -m pipelines.schedule`: task runner, retries, repo."""
    parser.add_argument("--task-runner", choices=TASK_RUNNERS, default="threads",
                        help="threads (default) or dask (a local cluster, or the one at --dask-address)")
    parser.add_argument("--max-workers", type=int,
                        help="parallel stages with threads (default: CPU count), or local Dask workers (default 2)")
    parser.add_argument("--dask-address", help="scheduler of a running Dask cluster, e.g. tcp://10.0.0.5:8786")
    parser.add_argument("--retries", type=int, default=2, help="retries of a failed stage (default 2)")
    parser.add_argument("--retry-delay", type=float, default=5.0,
                        help="seconds before the first retry, doubling after each (default 5)")
    parser.add_argument("--repo", help="the DVC repository (default: the one containing the current directory)")
    parser.add_argument("--no-stage-server", dest="stage_server", action="store_false",
                        help="start every stage command as a fresh Python process (default: forks of a stage "
                             "server with torch and MLflow imported, ~5 s fewer per stage)")


def check_runner_arguments(args: argparse.Namespace) -> None:
    """One-line errors for bad --max-workers / --retries / --retry-delay values."""
    if args.max_workers is not None and args.max_workers < 1:
        raise DiwaError("--max-workers: must be at least 1")
    if args.retries < 0:
        raise DiwaError("--retries: must not be negative")
    if args.retry_delay < 0:
        raise DiwaError("--retry-delay: must not be negative")


def build_flow(task_runner: str = "threads", max_workers: int | None = None,
               dask_address: str | None = None) -> Flow[..., dict[str, str]]:
    """The pipeline flow with the chosen task runner."""
    return pipeline.with_options(task_runner=make_task_runner(task_runner, max_workers, dask_address))


def check_inputs(repo: str | None, stages: Sequence[str] | None, params_set: Sequence[str] | None) -> Path:
    """Fail fast, before Prefect starts, on a bad repo, stage name or override; return the repo root."""
    from diwa.config import load_params

    root = find_root(repo)
    if params_set:
        load_params(root / "params.yaml", params_set)
    elif stages:  # with --params-set the DAG (e.g. the foreach items) may change: the flow checks then
        select_stages(load_dag(root), stages)
    return root


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the flow once; exit 0 if every stage succeeded, 1 if one failed, 2 on bad input.

    The temporary Prefect server (without PREFECT_API_URL) ends with this process, however it ends (SIGKILL too).
    """
    parser = argparse.ArgumentParser(prog="python -m pipelines.flow", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stages", nargs="+", metavar="NAME",
                        help="run these stages (or foreach groups, or a pipeline file such as language/dvc.yaml) "
                             "and their upstream stages only (default: dvc.yaml's stages)")
    parser.add_argument("--params-set", nargs="+", metavar="KEY=VALUE",
                        help="edit params.yaml IN PLACE before running (kept afterwards, like dvc exp run -S)")
    add_runner_arguments(parser)
    args = parser.parse_args(argv)
    try:
        check_runner_arguments(args)
        root = check_inputs(args.repo, args.stages, args.params_set)
        if args.params_set:
            print(f"warning: --params-set edits {root / 'params.yaml'} in place and leaves it changed "
                  f"(`git diff params.yaml` shows it, `git checkout params.yaml` undoes it)", file=sys.stderr)
        flow_fn = build_flow(args.task_runner, args.max_workers, args.dask_address)
    except DiwaError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    start_ephemeral_api()  # now rather than at the first API call, so that it is tied to this process
    state = flow_fn(repo=str(root), stages=args.stages, params_set=args.params_set, retries=args.retries,
                    retry_delay_s=args.retry_delay, stage_server=args.stage_server, return_state=True)
    if not state.is_completed():
        print(f"error: {state.message}", file=sys.stderr)
        return 1
    for name, outcome in state.result().items():
        print(f"{name}: {outcome}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`diwa schedule` (serve the pipeline flow on a cron schedule plus a new-data trigger) and `diwa compare`.

  diwa schedule [--cron "0 3 * * *"] [--poll-interval 600] [--port 4200] [--task-runner threads|dask]
  diwa compare [--experiment NAME] [--filter "MLflow filter"] [--sort METRIC] [--json | --csv]

Also runnable on its own: `python -m diwa.cli_orchestration schedule|compare ...`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from collections.abc import Sequence
from typing import Any

from diwa.errors import DiwaError

DEFAULT_CRON = "0 3 * * *"  # kept equal to pipelines.schedule.DEFAULT_CRON (that module needs the repo on sys.path)


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared by `python -m pipelines.flow` and `diwa schedule`: task runner, retries, repo."""
    parser.add_argument("--task-runner", choices=("threads", "dask"), default="threads",
                        help="threads (default) or dask (a local cluster, or the one at --dask-address)")
    parser.add_argument("--max-workers", type=int,
                        help="parallel stages with threads (default: CPU count), or local Dask workers (default 2)")
    parser.add_argument("--dask-address", help="scheduler of a running Dask cluster, e.g. tcp://10.0.0.5:8786")
    parser.add_argument("--retries", type=int, default=2, help="retries of a failed stage (default 2)")
    parser.add_argument("--retry-delay", type=float, default=5.0,
                        help="seconds before the first retry, doubling after each (default 5)")
    parser.add_argument("--repo", help="the DVC repository (default: the one containing the current directory)")


def check_runner_arguments(args: argparse.Namespace) -> None:
    """One-line errors for bad --max-workers / --retries / --retry-delay values."""
    if args.max_workers is not None and args.max_workers < 1:
        raise DiwaError("--max-workers: must be at least 1")
    if args.retries < 0:
        raise DiwaError("--retries: must not be negative")
    if args.retry_delay < 0:
        raise DiwaError("--retry-delay: must not be negative")


def _repo_root(repo: str | None) -> Path:
    from dvc.exceptions import NotDvcRepoError
    from dvc.repo import Repo

    start = Path(repo or ".").resolve()
    try:
        return Path(Repo.find_root(str(start)))
    except NotDvcRepoError:
        raise DiwaError(f"{start}: not inside a DVC repository (no .dvc/ found)") from None


def _import_pipelines(root: Path) -> Any:
    """Import the checkout's `pipelines` package (it lives beside stages/, not in the installed package)."""
    if not (root / "pipelines" / "flow.py").exists():
        raise DiwaError(f"{root}: no pipelines/flow.py (run diwa schedule inside the diwa repository)")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import pipelines.flow
    import pipelines.schedule

    return pipelines


def cmd_schedule(args: argparse.Namespace) -> None:
    """Serve the pipeline flow: a cron deployment and a new-data polling deployment (Ctrl-C stops)."""
    check_runner_arguments(args)
    root = _repo_root(args.repo)
    pipelines = _import_pipelines(root)
    pipelines.schedule.check_cron(args.cron, args.timezone)
    pipelines.flow.check_inputs(str(root), args.stages, None)
    flow = pipelines.flow.build_flow(args.task_runner, args.max_workers, args.dask_address)
    parameters = {"stages": args.stages, "retries": args.retries, "retry_delay_s": args.retry_delay}
    pipelines.schedule.serve_pipeline(flow, root, cron=args.cron, poll_interval_s=args.poll_interval,
                                      timezone=args.timezone, parameters=parameters, host=args.host,
                                      port=args.port, server_timeout_s=args.server_timeout)


def _tracking(params_path: str) -> tuple[Path, Any]:
    from diwa.config import TrackingConfig, load_section

    path = Path(params_path)
    if path.exists():
        return path.resolve().parent, load_section(path, "tracking")
    return Path.cwd(), TrackingConfig()


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _print_table(comparison: Any, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    table.add_column("", no_wrap=True)
    for run in comparison.runs:
        table.add_column(run.pipeline_run_id[:12], justify="right")
    records = comparison.records()
    rows = ["start_time", "status", "git_commit", *comparison.param_columns, *comparison.metric_columns]
    for i, row in enumerate(rows):
        style = "bold" if i < 3 else ("cyan" if row in comparison.param_columns else None)
        table.add_row(row, *[_fmt(r[row] if row != "git_commit" else (r[row] or "")[:12]) for r in records],
                      style=style, end_section=row in ("git_commit", *comparison.param_columns[-1:]))
    console = Console()
    if not console.is_terminal:  # piped: wide enough for whole names instead of rich's 80 columns
        console = Console(width=max(80, max(map(len, rows)) + 4 + 23 * len(records)))
    console.print(table)


def cmd_compare(args: argparse.Namespace) -> None:
    """Print pipeline runs side by side: the params that differ and their metrics, sorted by a metric."""
    import mlflow

    from diwa.compare import compare, search_pipeline_runs, to_csv, to_json
    from diwa.tracking import tracking_uri

    if args.limit is not None and args.limit < 1:
        raise DiwaError("--limit: must be at least 1")
    root, cfg = _tracking(args.params)
    experiment = args.experiment or cfg.experiment
    uri = tracking_uri(root, cfg.tracking_uri)
    db = uri.removeprefix("sqlite:///")
    if uri.startswith("sqlite:///") and not Path(db).exists():
        raise DiwaError(f"no MLflow store at {db} (run the pipeline first, or set MLFLOW_TRACKING_URI)")
    client = mlflow.MlflowClient(tracking_uri=uri)
    runs = search_pipeline_runs(client, experiment, args.filter or "")
    comparison = compare(runs, sort=args.sort, ascending=args.ascending, metrics=args.metrics or (),
                         all_params=args.all_params, limit=args.limit)
    if args.json:
        print(to_json(comparison))
    elif args.csv:
        sys.stdout.write(to_csv(comparison))
    elif not comparison.runs:
        print(f"no pipeline runs in experiment {experiment!r}" + (f" matching {args.filter!r}" if args.filter else ""))
    else:
        order = f", sorted by {comparison.metric_columns[0] if comparison.derived else args.sort}" if args.sort else ""
        _print_table(comparison, f"{len(comparison.runs)} pipeline run(s) in experiment {experiment!r}{order}")


def add_subcommands(subparsers: Any) -> None:
    """Register `schedule` and `compare` on the `diwa` parser's subparsers."""
    p = subparsers.add_parser("schedule", help=cmd_schedule.__doc__, description=cmd_schedule.__doc__)
    p.add_argument("--cron", default=DEFAULT_CRON, help=f"cron schedule of the pipeline (default {DEFAULT_CRON!r})")
    p.add_argument("--timezone", help="IANA timezone of the cron schedule, e.g. Europe/Berlin (default UTC)")
    p.add_argument("--poll-interval", type=float, default=600.0,
                   help="seconds between new-data checks (default 600; 0 turns the trigger off)")
    p.add_argument("--stages", nargs="+", metavar="NAME", help="schedule only these stages and their upstream")
    p.add_argument("--host", default="127.0.0.1", help="host of the Prefect server started here (default loopback)")
    p.add_argument("--port", type=int, default=4200, help="port of the Prefect server started here (default 4200)")
    p.add_argument("--server-timeout", type=float, default=120.0,
                   help="seconds to wait for that server to become healthy (default 120)")
    add_runner_arguments(p)
    p.set_defaults(func=cmd_schedule)

    p = subparsers.add_parser("compare", help=cmd_compare.__doc__, description=cmd_compare.__doc__)
    p.add_argument("--experiment", help="MLflow experiment (default: tracking.experiment in params.yaml)")
    p.add_argument("--filter", help="MLflow search filter on the runs, e.g. \"params.`demos.episodes` = '50'\"")
    p.add_argument("--sort", metavar="METRIC", help="a metric column (collect_demos@open_drawer/expert_success_"
                   "rate) or a metric name, sorting by its mean over stages (expert_success_rate)")
    p.add_argument("--ascending", action="store_true", help="smallest first (default: largest first)")
    p.add_argument("--metrics", nargs="+", metavar="GLOB", help="metric columns to show, e.g. '*success_rate'")
    p.add_argument("--all-params", action="store_true", help="show every param, not only those that differ")
    p.add_argument("--limit", type=int, default=20, help="show at most N runs (default 20)")
    p.add_argument("--params", default="params.yaml", help="params file for the tracking settings")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print a JSON list of runs")
    out.add_argument("--csv", action="store_true", help="print CSV, one row per run")
    p.set_defaults(func=cmd_compare)


def main(argv: Sequence[str] | None = None) -> None:
    """Standalone entry point: `python -m diwa.cli_orchestration schedule|compare ...`."""
    parser = argparse.ArgumentParser(prog="diwa", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_subcommands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except DiwaError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

"""`diwa compare`: pipeline runs from MLflow side by side.

  diwa compare [--experiment NAME] [--filter "MLflow filter"] [--sort METRIC] [--json | --csv]

Also runnable on its own: `python -m diwa.cli_orchestration compare ...`. Scheduling is not here but in the
checkout's pipelines package (`python -m pipelines.schedule`), which imports diwa, never the reverse.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from collections.abc import Sequence
from typing import Any

from diwa.errors import DiwaError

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


def _search(uri: str, experiment: str, filter_string: str) -> list[Any]:
    """The experiment's pipeline runs in the store at `uri`; a store that is missing or no MLflow store is one error."""
    from mlflow.exceptions import MlflowException
    from sqlalchemy.exc import SQLAlchemyError

    from diwa.compare import search_pipeline_runs
    from diwa.tracking import open_store, sqlite_path

    db = sqlite_path(uri)
    if db is not None and not db.exists():
        raise DiwaError(f"no MLflow store at {db} (run the pipeline first, or set MLFLOW_TRACKING_URI)")
    local = Path(uri.removeprefix("file://")) if "://" not in uri or uri.startswith("file://") else None
    if local is not None and local.is_file():
        raise DiwaError(f"tracking URI {uri}: a file, not an MLflow store (use sqlite:///PATH or an mlruns folder)")
    try:
        return search_pipeline_runs(open_store(uri), experiment, filter_string)
    except SQLAlchemyError as err:
        reason = str(getattr(err, "orig", None) or err).splitlines()[0]
        raise DiwaError(f"tracking URI {uri}: not an MLflow store ({reason})") from None
    except MlflowException as err:
        raise DiwaError(f"tracking URI {uri}: {err.message.splitlines()[0]}") from None


def cmd_compare(args: argparse.Namespace) -> None:
    """Print pipeline runs side by side: the params that differ and their headline metrics, sorted by a metric."""
    from diwa.compare import compare, to_csv, to_json
    from diwa.tracking import tracking_uri

    if args.limit is not None and args.limit < 1:
        raise DiwaError("--limit: must be at least 1")
    root, cfg = _tracking(args.params)
    experiment = args.experiment or cfg.experiment
    runs = _search(tracking_uri(root, cfg.tracking_uri), experiment, args.filter or "")
    comparison = compare(runs, sort=args.sort, ascending=args.ascending, metrics=args.metrics or (),
                         all_params=args.all_params, limit=args.limit, all_metrics=args.all)
    if args.json:
        print(to_json(comparison))
    elif args.csv:
        sys.stdout.write(to_csv(comparison))
    elif not comparison.runs:
        print(f"no pipeline runs in experiment {experiment!r}" + (f" matching {args.filter!r}" if args.filter else ""))
    else:
        order = f", sorted by {comparison.sort_column}" if comparison.sort_column else ""
        _print_table(comparison, f"{len(comparison.runs)} pipeline run(s) in experiment {experiment!r}{order}")
        if comparison.hidden:
            print(f"{comparison.hidden} more metric columns: --all shows them all, --metrics GLOB some")


def add_subcommands(subparsers: Any) -> None:
    """Register `compare` on the `diwa` parser's subparsers."""
    p = subparsers.add_parser("compare", help=cmd_compare.__doc__, description=cmd_compare.__doc__)
    p.add_argument("--experiment", help="MLflow experiment (default: tracking.experiment in params.yaml)")
    p.add_argument("--filter", help="MLflow search filter on the runs, e.g. \"params.`demos.episodes` = '50'\"")
    p.add_argument("--sort", metavar="METRIC", help="a metric column (collect_demos@open_drawer/expert_success_"
                   "rate) or a metric name, sorting by its mean over stages (expert_success_rate)")
    p.add_argument("--ascending", action="store_true", help="smallest first (default: largest first)")
    shown = p.add_mutually_exclusive_group()
    shown.add_argument("--metrics", nargs="+", metavar="GLOB", help="metric columns to show, e.g. '*success_rate' "
                       "(default: the report's mean and per-skill success and difference, the world model's val_loss)")
    shown.add_argument("--all", action="store_true", help="show every metric column of every stage")
    p.add_argument("--all-params", action="store_true", help="show every param, not only those that differ")
    p.add_argument("--limit", type=int, default=20, help="show at most N runs (default 20)")
    p.add_argument("--params", default="params.yaml", help="params file for the tracking settings")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print a JSON list of runs")
    out.add_argument("--csv", action="store_true", help="print CSV, one row per run")
    p.set_defaults(func=cmd_compare)


def main(argv: Sequence[str] | None = None) -> None:
    """Standalone entry point: `python -m diwa.cli_orchestration compare ...`."""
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

"""Exit 0 when the whole DAG is up to date, without starting Prefect or an MLflow run; 1 when a stage would run.

    python -m pipelines.uptodate [--repo DIR] [--stages NAME ...]

What `make repro` asks first: a flow run that would skip every stage costs a Prefect server's start
(~20 s) for nothing. The always-changed env_info stage re-runs its command in place (its output is not in
DVC's cache); then DVC's own check decides for every stage (pipelines.dag.stale_stages). Exit 1 also when
that cannot be known (DVC's lock busy, env_info failing): then the flow runs and decides.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from typing import Sequence

from pipelines.dag import DagError, DagStage, find_root, stale_stages


def main(argv: Sequence[str] | None = None) -> int:
    """Print what would run (or that nothing would) and return the exit code."""
    parser = argparse.ArgumentParser(prog="python -m pipelines.uptodate", description=__doc__.splitlines()[0])
    parser.add_argument("--repo", default=None, help="the DVC repository (default: the current directory's)")
    parser.add_argument("--stages", nargs="+", metavar="NAME", default=None,
                        help="ask about these stages (or groups, or a pipeline file) and their upstream stages only "
                             "(default: dvc.yaml's, the default pipeline)")
    args = parser.parse_args(argv)
    try:
        root = find_root(args.repo)

        def refresh(stage: DagStage) -> bool:
            return subprocess.run(stage.cmd, shell=True, cwd=root, stdout=subprocess.DEVNULL).returncode == 0

        stale = stale_stages(root, refresh, args.stages)
    except DagError as err:
        print(f"uptodate: {err}", file=sys.stderr)
        return 1
    if stale is None:
        print("uptodate: cannot tell without running the flow")
        return 1
    if stale:
        print(f"uptodate: {len(stale)} stage(s) to run: {', '.join(sorted(stale)[:5])}{' ...' if len(stale) > 5 else ''}")
        return 1
    print("uptodate: every stage is up to date (DVC's check); nothing to run")
    return 0


if __name__ == "__main__":
    sys.exit(main())

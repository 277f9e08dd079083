"""Where the default DAG's time goes: per stage wall, CPU, DVC's share, and (profiled) torch/MuJoCo/I/O shares.

Two sources, both written by an ordinary flow run (`make repro`):

- the flow's MLflow parent run: `stage/<name>/wall_s`, `cpu_s`, `max_rss_mb` of each stage's
  `dvc repro --single-item` process (pipelines/stage.py), and each stage's own run `wall_time_s`
  (the stage's command from its MLflow run's start to its end);
- with `DIWA_PROFILE=<folder>` set for the run, each stage's cProfile stats (stages/common.py),
  which this script sorts into torch, MuJoCo, I/O, tracking and plain Python.

    python -m bench.dag_profile                       # the latest pipeline run in ./mlflow.db
    python -m bench.dag_profile --profiles data/profile --markdown
    python -m bench.dag_profile --simulate 2          # + that run's stage times replayed on 2 workers

`--simulate N` replays the measured stage wall times on N workers under two schedules: the flow's
old one (stages submitted in dvc.yaml's order, each worker takes the next and waits there for its
upstream stages) and list scheduling by critical path (pipelines.flow.run_dag today). The old
schedule's makespan beside the run's measured wall time says how far to trust the model.

cProfile adds its own overhead (most in Python-heavy loops), so the shares come from a profiled run
and the wall times from an unprofiled one.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pstats
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

CATEGORIES = ("imports", "torch", "mujoco", "io", "tracking", "python")
# Which package a profiled function's file (or a builtin's name) belongs to, first match wins.
_MARKERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("imports", ("<frozen importlib", "marshal.loads", "builtins.exec", "builtins.compile", "__build_class__",
                 "_imp.", "/importlib/")),
    ("torch", ("/torch/", "torch._c", "'torch.", "of 'torch", "<built-in method torch", "_tensor", "tensor'")),
    ("mujoco", ("/mujoco/", "mujoco", "mj_")),
    ("io", ("/h5py/", "h5py", "/pickle", "/json/", "/zipfile", "/gzip", "/shutil", "/io.py", "/os.py",
            "method 'read'", "method 'write'", "built-in method io.open", "posix.", "_io.")),
    ("tracking", ("/mlflow/", "/sqlalchemy/", "/alembic/", "/sqlite3/", "/matplotlib/", "/imageio", "/PIL/")),
)


def category(file: str, name: str) -> str:
    """The category of one profiled function, from its file path or, for a builtin, its printed name."""
    text = f"{file} {name}".lower() if file == "~" else file.lower()
    for cat, markers in _MARKERS:
        if any(m.lower() in text for m in markers):
            return cat
    return "python"


def profile_shares(prof: Path) -> dict[str, float]:
    """Seconds of own time (cProfile's tottime) per category in one stage's stats."""
    stats = pstats.Stats(str(prof))
    out: dict[str, float] = defaultdict(float)
    for (file, _line, name), (_cc, _nc, tottime, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        out[category(file, name)] += tottime
    return {c: out.get(c, 0.0) for c in CATEGORIES}


def read_profiles(folder: Path) -> dict[str, dict[str, float]]:
    """stage -> {startup_s, main_s, torch, mujoco, io, tracking, python} for each profiled stage in `folder`."""
    rows: dict[str, dict[str, float]] = {}
    for meta in sorted(folder.rglob("*.json")):  # also one sub-folder per stage run by hand
        info = json.loads(meta.read_text())
        prof = meta.with_suffix(".prof")
        # c5d69d5's hook names a stage run as `python -m stages.X` "__main__": then its folder names it
        name = info["stage"].replace("__main__", meta.parent.name)
        if prof.exists():
            rows[name] = {"startup_s": info["startup_s"], "main_s": info["main_s"], **profile_shares(prof)}
    return rows


def latest_pipeline(root: Path) -> tuple[Any, list[Any]]:
    """The latest finished pipeline parent run in the repo's MLflow store and its stage runs."""
    from diwa.compare import PIPELINE_ID_TAG, PIPELINE_KIND, RUN_KIND_TAG
    from pipelines.runs import tracking_client, tracking_config

    client, experiment_id = tracking_client(root, tracking_config(root))
    parents = client.search_runs([experiment_id], f"tags.`{RUN_KIND_TAG}` = '{PIPELINE_KIND}' and "
                                 "attributes.status = 'FINISHED'", order_by=["attributes.start_time DESC"],
                                 max_results=1)
    if not parents:
        raise SystemExit("error: no finished pipeline run in MLflow: run `make repro` first")
    parent = parents[0]
    pid = parent.data.tags[PIPELINE_ID_TAG]
    children = client.search_runs([experiment_id], f"tags.`{PIPELINE_ID_TAG}` = '{pid}' and "
                                  f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'", max_results=1000)
    return parent, children


def stage_table(parent: Any, children: Sequence[Any]) -> dict[str, dict[str, float]]:
    """stage -> {wall_s, cpu_s, max_rss_mb, command_s} from a pipeline run and its stage runs."""
    rows: dict[str, dict[str, float]] = defaultdict(dict)
    for key, value in parent.data.metrics.items():
        if key.startswith("stage/"):
            _, name, cost = key.split("/", 2)
            stage, _, item = name.partition(".")
            rows[f"{stage}@{item}" if item else stage][cost] = value
    for run in children:
        tags = run.data.tags
        stage, skill, seed = tags.get("diwa.stage"), tags.get("diwa.skill"), tags.get("diwa.seed")
        for name in (f"{stage}@{skill}-{seed}", f"{stage}@{skill}", stage):  # foreach/matrix names, then plain
            if name in rows and "wall_time_s" in run.data.metrics:
                rows[name]["command_s"] = run.data.metrics["wall_time_s"]
                break
    return dict(rows)


def critical_path_s_of(dag: Sequence[Any], seconds: Mapping[str, float]) -> dict[str, float]:
    """pipelines.dag.critical_path_s with measured seconds as each stage's cost."""
    from pipelines.dag import critical_path_s

    return critical_path_s([dataclasses.replace(s, cost_s=seconds.get(s.name, 0.0)) for s in dag])


def _group(name: str) -> str:
    return name.split("@", 1)[0]


def summarise(rows: Mapping[str, Mapping[str, float]], profiles: Mapping[str, Mapping[str, float]]
              ) -> list[dict[str, Any]]:
    """One row per stage kind (per-skill stages pooled): count, wall/CPU sums and ranges, shares."""
    groups: dict[str, list[str]] = defaultdict(list)
    for name in list(rows) + [p for p in profiles if p not in rows]:
        groups[_group(name)].append(name)
    out = []
    for group, names in groups.items():
        timed = [rows[n] for n in names if n in rows]
        walls = [r["wall_s"] for r in timed if "wall_s" in r]
        row: dict[str, Any] = {"stage": group, "n": len(names),
                               "wall_s": sum(walls), "wall_min": min(walls, default=float("nan")),
                               "wall_max": max(walls, default=float("nan")),
                               "cpu_s": sum(r.get("cpu_s", 0.0) for r in timed),
                               "outside_s": sum(r["wall_s"] - r["command_s"] for r in timed
                                                if "command_s" in r and "wall_s" in r)}
        profs = [profiles[n] for n in names if n in profiles]
        if profs:
            total = sum(p["main_s"] + p["startup_s"] for p in profs)
            row["startup"] = sum(p["startup_s"] for p in profs) / total
            for cat in CATEGORIES:
                row[cat] = sum(p[cat] for p in profs) / total
        out.append(row)
    return sorted(out, key=lambda r: -r["wall_s"])


def render(summary: Sequence[Mapping[str, Any]], markdown: bool) -> str:
    """The summary as a Markdown table (or aligned text)."""
    cols = ["stage", "n", "wall_s", "range", "cpu_s", "outside_s", "startup", *CATEGORIES]
    lines = []
    for r in summary:
        cells = [r["stage"], str(r["n"]), f"{r['wall_s']:.0f}",
                 f"{r['wall_min']:.0f}-{r['wall_max']:.0f}" if r["n"] > 1 else "",
                 f"{r['cpu_s']:.0f}", f"{r['outside_s']:.0f}"]
        cells += [f"{100 * r[c]:.0f}%" if c in r else "" for c in ["startup", *CATEGORIES]]
        lines.append(cells)
    total = sum(r["wall_s"] for r in summary)
    lines.append(["all stages (sum)", str(sum(r["n"] for r in summary)), f"{total:.0f}", "",
                  f"{sum(r['cpu_s'] for r in summary):.0f}", f"{sum(r['outside_s'] for r in summary):.0f}"]
                 + [""] * (1 + len(CATEGORIES)))
    if markdown:
        head = "| " + " | ".join(cols) + " |\n| " + " | ".join("---" for _ in cols) + " |"
        return head + "\n" + "\n".join("| " + " | ".join(c) + " |" for c in lines)
    widths = [max(len(c), *(len(row[i]) for row in lines)) for i, c in enumerate(cols)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*cols)] + [fmt.format(*row) for row in lines])


def simulate(dag: Sequence[Any], seconds: Mapping[str, float], workers: int, fifo: bool) -> float:
    """Makespan (s) of `dag` (pipelines.dag.DagStage, dependency order) with these stage durations on `workers`:
    `fifo` takes stages in DAG order, a worker waiting for the upstream of the one it took; else list scheduling
    by critical_path_s over the same durations (ready stages only, longest chain first)."""
    import heapq

    names = {s.name for s in dag}
    ups = {s.name: [u for u in s.upstream if u in names] for s in dag}
    end: dict[str, float] = {}
    free = [0.0] * workers  # when each worker is next free
    if fifo:
        for stage in dag:
            w = min(range(workers), key=free.__getitem__)
            start = max([free[w]] + [end[u] for u in ups[stage.name]])
            end[stage.name] = free[w] = start + seconds.get(stage.name, 0.0)
        return max(end.values(), default=0.0)
    rank = critical_path_s_of(dag, seconds)
    waiting, running, now = set(names), [], 0.0  # running: heap of (end, name)
    while waiting or running:
        ready = sorted((n for n in waiting if all(u in end and end[u] <= now for u in ups[n])), key=lambda n: -rank[n])
        for name in ready[:workers - len(running)]:
            waiting.discard(name)
            heapq.heappush(running, (now + seconds.get(name, 0.0), name))
        now, name = heapq.heappop(running)
        end[name] = now
    return max(end.values(), default=0.0)


def main(argv: Sequence[str] | None = None) -> None:
    """Print the per-stage profile of the latest pipeline run (and of the cProfile files, if given)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="repository root (default: here)")
    parser.add_argument("--profiles", type=Path, help="the DIWA_PROFILE folder of a profiled run")
    parser.add_argument("--no-mlflow", action="store_true", help="only the cProfile files")
    parser.add_argument("--markdown", action="store_true", help="a Markdown table (docs/timings.md)")
    parser.add_argument("--simulate", type=int, metavar="N", help="replay the stage times on N workers, both schedules")
    args = parser.parse_args(argv)
    rows: dict[str, dict[str, float]] = {}
    if not args.no_mlflow:
        parent, children = latest_pipeline(args.root.resolve())
        rows = stage_table(parent, children)
        wall = parent.data.metrics.get("pipeline/wall_time_s", float("nan"))
        print(f"pipeline run {parent.info.run_id} ({parent.data.tags.get('diwa.git_commit', '?')}): "
              f"{wall / 60:.1f} min wall, {len(rows)} stages ran")
    profiles = read_profiles(args.profiles) if args.profiles else {}
    print(render(summarise(rows, profiles), args.markdown))
    if args.simulate:
        from pipelines.dag import load_dag, select_stages

        dag = select_stages(load_dag(args.root.resolve()), None)  # the default pipeline, what `make` runs
        names = {s.name for s in dag}
        seconds = {n: r["wall_s"] for n, r in rows.items() if "wall_s" in r and n in names}
        old, new = (simulate(dag, seconds, args.simulate, fifo) for fifo in (True, False))
        print(f"the default pipeline ({len(dag)} stages) replayed on {args.simulate} workers: dvc.yaml order {old / 60:.1f} min, critical path first "
              f"{new / 60:.1f} min (sum of stage times {sum(seconds.values()) / 60:.1f} min, the longest chain "
              f"{max(critical_path_s_of(dag, seconds).values(), default=0.0) / 60:.1f} min)")
    print("wall_s/cpu_s: the stages' `dvc repro` processes (sums over per-skill stages); outside_s: their wall "
          "minus the stage command's own MLflow run (DVC's checks and caching, process start, imports); "
          "startup..python: shares of the profiled processes' time (cProfile own time; startup = imports)")


if __name__ == "__main__":
    main()

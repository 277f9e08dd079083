"""The DAG as DVC itself sees it: stages (foreach items expanded), their upstream stages, their files."""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from diwa.errors import DiwaError

# Stages whose outputs are the pipeline's raw data: the new-data trigger fingerprints them.
DATA_STAGE_PREFIXES = ("collect_",)
DEFAULT_COST_S = 30.0  # a stage's expected seconds when dvc.yaml's `meta: {cost_s: ...}` does not say
DEFAULT_DVCFILE = "dvc.yaml"  # the default pipeline (what plain `dvc repro` runs); others, e.g. language/dvc.yaml, on demand


class DagError(DiwaError):
    """The DVC project cannot be read, or a stage name does not exist."""


@dataclass(frozen=True)
class DagStage:
    """One runnable DVC stage: `name` is DVC's address (`collect_demos@open_drawer`, `language/dvc.yaml:report_language`
    for a stage of another pipeline file)."""

    name: str
    cmd: str
    upstream: tuple[str, ...] = ()
    outs: tuple[str, ...] = ()
    metrics: tuple[str, ...] = field(default=(), compare=False)
    always_changed: bool = field(default=False, compare=False)  # dvc.yaml's always_changed (env_info)
    cost_s: float = field(default=DEFAULT_COST_S, compare=False)  # dvc.yaml's meta.cost_s: the flow runs long chains first
    dvcfile: str = field(default=DEFAULT_DVCFILE, compare=False)  # the pipeline file defining it, relative to the root

    @property
    def bare_name(self) -> str:
        """The name without its pipeline file's prefix: the key of its entry in that file's lock."""
        return self.name.rsplit(":", 1)[-1]

    @property
    def group(self) -> str:
        """The dvc.yaml entry the stage comes from (`collect_demos` for `collect_demos@open_drawer`)."""
        return self.name.split("@", 1)[0]

    def matches(self, name: str) -> bool:
        """Whether `name` selects this stage: its address, its foreach group, either without the pipeline
        file's prefix (`evaluate_language`), or its pipeline file (`language/dvc.yaml`: all of that file)."""
        bare = self.bare_name
        return name in (self.name, self.group, bare, bare.split("@", 1)[0], self.dvcfile)


@dataclass(frozen=True)
class Fingerprint:
    """A digest of the data stages' recorded outputs (path -> md5 from dvc.lock and .dvc files)."""

    digest: str
    parts: dict[str, str]


def find_root(start: str | Path | None = None) -> Path:
    """The DVC repository root containing `start` (default: the current directory)."""
    from dvc.exceptions import NotDvcRepoError
    from dvc.repo import Repo

    try:
        return Path(Repo.find_root(str(Path(start or os.getcwd()).resolve())))
    except NotDvcRepoError:
        raise DagError(f"{start or os.getcwd()}: not inside a DVC repository (no .dvc/ found)") from None


def _rel(root: str, path: str) -> str:
    return os.path.relpath(path, root)


def _address(stage, root: str) -> str:  # noqa: ANN001 - a dvc Stage
    """DVC's stage address relative to the repo root (DVC's own `addressing` is relative to the cwd)."""
    dvcfile = _rel(root, stage.dvcfile.path)
    return stage.name if dvcfile == "dvc.yaml" else f"{dvcfile}:{stage.name}"


def _index_stages(root: Path):  # noqa: ANN202 - dvc types
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    try:
        repo = Repo(str(root))
    except DvcException as err:
        raise DagError(f"{root}: {err}") from None
    try:
        return repo, list(repo.index.stages), repo.index.graph
    except DvcException as err:
        repo.close()
        raise DagError(f"{root}: dvc.yaml: {err}") from None


def _toposort(stages: list[DagStage]) -> list[DagStage]:
    """Dependencies first; otherwise keep dvc.yaml order (DVC has already rejected cycles)."""
    done: set[str] = set()
    order: list[DagStage] = []
    pending = list(stages)
    while pending:
        ready = next(s for s in pending if all(u in done for u in s.upstream))
        pending.remove(ready)
        done.add(ready.name)
        order.append(ready)
    return order


def _dag(repo, stages, graph) -> list[DagStage]:  # noqa: ANN001 - dvc types
    """The DagStages of an index's stages with a command, in dependency order."""
    from dvc.stage import PipelineStage

    names = {s: _address(s, repo.root_dir) for s in stages if isinstance(s, PipelineStage) and s.cmd}
    dag = []
    for s, name in names.items():
        # DVC's graph points from a stage to the stages it depends on.
        upstream = tuple(sorted(names[d] for d in graph.successors(s) if d in names))
        cmd = s.cmd if isinstance(s.cmd, str) else " && ".join(s.cmd)
        dag.append(DagStage(name=name, cmd=cmd, upstream=upstream,
                            outs=tuple(_rel(repo.root_dir, o.fs_path) for o in s.outs),
                            metrics=tuple(_rel(repo.root_dir, o.fs_path) for o in s.outs if o.metric),
                            always_changed=bool(getattr(s, "always_changed", False)),
                            cost_s=float((s.meta or {}).get("cost_s", DEFAULT_COST_S)),
                            dvcfile=_rel(repo.root_dir, s.dvcfile.path)))
    return _toposort(dag)


def load_dag(root: str | Path) -> list[DagStage]:
    """Every stage with a command, in dependency order, read from DVC's index (dvc.yaml + foreach)."""
    repo, stages, graph = _index_stages(Path(root))
    try:
        return _dag(repo, stages, graph)
    finally:
        repo.close()


def critical_path_s(dag: Sequence[DagStage]) -> dict[str, float]:
    """Each stage's cost_s plus the longest chain of cost_s downstream of it: the seconds the DAG needs
    at least once it starts (the list-scheduling priority: the flow starts the longest chain first)."""
    downstream: dict[str, list[str]] = {s.name: [] for s in dag}
    for stage in dag:
        for up in stage.upstream:
            if up in downstream:
                downstream[up].append(stage.name)
    out: dict[str, float] = {}
    for stage in _toposort(list(dag))[::-1]:  # every downstream stage before its upstream ones
        out[stage.name] = stage.cost_s + max((out[d] for d in downstream[stage.name]), default=0.0)
    return out


def changed_stages(root: str | Path, names: Iterable[str]) -> set[str] | None:
    """Which of `names` DVC finds out of date, by the check `dvc repro` makes (`Stage.changed()`).

    Returns None when DVC's repo lock is busy (another dvc command is running): then ask nothing.
    """
    from dvc.lock import LockError
    from dvc.repo import lock_repo

    wanted = set(names)
    repo, _, _ = _index_stages(Path(root))
    try:
        with lock_repo(repo):
            return {name for s in repo.index.stages if (name := _address(s, repo.root_dir)) in wanted and _changed(s)}
    except LockError:
        return None
    finally:
        repo.close()


def prune_lockfiles(root: str | Path, dag: Sequence[DagStage]) -> dict[str, list[str]]:
    """Drop the dvc.lock entries of stages the pipeline files no longer define; return lock file -> names dropped.

    DVC keeps such an entry (a foreach item gone with its param, e.g. a seed; treeverse/dvc#5293), and every
    `dvc repro` parses and rewrites the whole lock file, so each one costs every stage run (175 entries for 71
    stages: ~2 s of DVC's ~3 s per stage). DVC's run-cache still restores a dropped stage's outputs if it comes back.
    """
    from dvc.repo import Repo, lock_repo
    from dvc.utils.serialize import load_yaml, modify_yaml

    defined: dict[str, set[str]] = {}
    for stage in dag:
        lock = str(Path(stage.dvcfile).with_suffix(".lock"))  # DVC's: dvc.yaml -> dvc.lock beside it
        defined.setdefault(lock, set()).add(stage.bare_name)
    dropped: dict[str, list[str]] = {}
    with Repo(str(root)) as repo, lock_repo(repo):
        for lock, names in defined.items():
            path = Path(root) / lock
            if not path.exists():
                continue
            gone = [name for name in (load_yaml(str(path)) or {}).get("stages", {}) if name not in names]
            if not gone:
                continue  # not rewritten
            with modify_yaml(str(path)) as data:  # DVC's own round trip: the file stays as DVC writes it
                for name in gone:
                    del data["stages"][name]
            dropped[lock] = gone
    return dropped


def select_stages(dag: Sequence[DagStage], names: Iterable[str] | None) -> list[DagStage]:
    """The named stages (see `DagStage.matches`) plus everything upstream; no names: the default pipeline
    (dvc.yaml's stages, what plain `dvc repro` runs)."""
    names = list(names or [DEFAULT_DVCFILE])
    by_name = {s.name: s for s in dag}
    wanted: set[str] = set()
    for name in names:
        hits = [s.name for s in dag if s.matches(name)]
        if not hits:
            raise DagError(f"unknown stage {name!r} (stages: {', '.join(s.name for s in dag)})")
        wanted.update(hits)
    todo = list(wanted)
    while todo:
        for up in by_name[todo.pop()].upstream:
            if up not in wanted:
                wanted.add(up)
                todo.append(up)
    return [s for s in dag if s.name in wanted]


def data_fingerprint(root: str | Path, prefixes: Sequence[str] = DATA_STAGE_PREFIXES) -> Fingerprint:
    """Digest of the md5s DVC records for the data stages' outputs and for `dvc add`-ed data."""
    from dvc.stage import PipelineStage

    repo, stages, _ = _index_stages(Path(root))
    try:
        parts: dict[str, str] = {}
        for s in stages:
            is_data_stage = isinstance(s, PipelineStage) and s.name.split("@", 1)[0].startswith(tuple(prefixes))
            if is_data_stage or s.is_data_source or s.is_import:
                for out in s.outs:
                    if not out.metric and not out.plot:
                        parts[_rel(repo.root_dir, out.fs_path)] = out.hash_info.value or "missing"
    finally:
        repo.close()
    blob = json.dumps(parts, sort_keys=True).encode()
    return Fingerprint(digest=hashlib.sha256(blob).hexdigest()[:16], parts=parts)


def _changed(stage, always_changed_counts: bool = True) -> bool:  # noqa: ANN001 - a dvc Stage
    """DVC's check (`Stage.changed()`); with always_changed_counts False a stage marked always_changed is
    judged like any other, on its definition, deps and outputs."""
    if always_changed_counts or not getattr(stage, "always_changed", False):
        return stage.changed()
    return stage.changed_stage() or stage._changed_deps() or stage.changed_outs()


def stale_stages(root: str | Path, refresh: Callable[[DagStage], bool],
                 names: Iterable[str] | None = None) -> set[str] | None:
    """Every stage DVC would run for `names` (`select_stages`; default: the default pipeline), asked without
    running any: None when that cannot be known here.

    A stage marked always_changed (env_info) is out of date for DVC by definition; `refresh(stage)` re-runs
    its command in place, outside DVC, and it counts as up to date when its outputs, deps and definition
    still match dvc.lock afterwards. That is only sound for a stage with no upstream whose outputs DVC
    does not cache (it would otherwise bypass the cache): for any other always_changed stage (asked before
    anything runs), or when `refresh` fails or DVC's lock is busy, the answer is None.
    """
    from dvc.lock import LockError
    from dvc.repo import lock_repo

    repo, stages, graph = _index_stages(Path(root))
    try:
        dag = {s.name: s for s in select_stages(_dag(repo, stages, graph), names)}
        by_name = {name: s for s in stages if (name := _address(s, repo.root_dir)) in dag}
        always = [dag[name] for name in by_name if dag[name].always_changed]
        if any(a.upstream or any(o.use_cache for o in by_name[a.name].outs) for a in always):
            return None
        if not all(refresh(a) for a in always):
            return None
        with lock_repo(repo):
            return {name for name, s in by_name.items() if _changed(s, always_changed_counts=False)}
    except LockError:
        return None
    finally:
        repo.close()

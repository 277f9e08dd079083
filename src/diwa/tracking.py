"""MLflow: the one place that knows run names, tags, params and artifacts of the stages."""
from __future__ import annotations

import fcntl
import logging
import numbers
import os
import socket
import subprocess
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from diwa.config import TrackingConfig

if TYPE_CHECKING:
    from mlflow import MlflowClient

PARAM_MAX_CHARS = 500
_BATCH = 100  # MLflow accepts at most 100 params / 1000 metrics per log_batch
HOST_TAG = "diwa.host"
PID_TAG = "diwa.pid"
PROCESS_START_TAG = "diwa.process_start"  # the process's start time (Linux clock ticks): tells a reused pid apart
KILLED_TAG = "diwa.killed_reason"
ROLLOUT_KIND = "rollout"  # diwa.run_kind of `diwa rollout` runs (no pipeline run id: `diwa compare` skips them)
STALE_AFTER_S = 7 * 24 * 3600  # another host's RUNNING run older than this is taken as dead
_log = logging.getLogger(__name__)


def _quiet() -> None:
    for name in ("alembic", "mlflow"):
        logging.getLogger(name).setLevel(logging.WARNING)


def tracking_uri(repo_root: Path, configured: str | None) -> str:
    """MLFLOW_TRACKING_URI, else the configured URI, else sqlite:///<repo_root>/mlflow.db (absolute)."""
    env = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    if env:
        return env
    root = Path(repo_root).resolve()
    if configured:
        rest = configured.removeprefix("sqlite:///")
        if configured.startswith("sqlite:///") and not rest.startswith("/"):
            return f"sqlite:///{root / rest}"  # anchor a relative SQLite path on the repo root
        return configured
    return f"sqlite:///{root / 'mlflow.db'}"


def sqlite_path(uri: str) -> Path | None:
    """The database file of a sqlite:/// URI (None for other backends and in-memory SQLite)."""
    if not uri.startswith("sqlite:///"):
        return None
    path = uri.removeprefix("sqlite:///").partition("?")[0]
    return Path(path) if path and path != ":memory:" else None


@contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """Hold the lock file beside a SQLite store (exclusive across processes); a no-op for other backends."""
    db = sqlite_path(uri)
    try:
        fh = open(db.with_name(db.name + ".lock"), "a") if db is not None else None
    except OSError:  # no such folder, or read-only: MLflow reports that itself (and cannot migrate there either)
        fh = None
    if fh is None:
        yield
        return
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def open_store(uri: str) -> MlflowClient:
    """An MlflowClient on `uri`; on SQLite it is created under store_lock, so only one process creates/migrates."""
    import mlflow

    _quiet()
    with store_lock(uri):
        return mlflow.MlflowClient(tracking_uri=uri)  # constructs the store: creates or migrates a fresh database


def ensure_experiment(name: str, repo_root: Path, configured: str | None = None) -> str:
    """Set the tracking URI and create the experiment (artifacts in <repo_root>/mlartifacts/<name>); return its id.

    Safe when several processes start on a fresh SQLite store at once: all of it runs under store_lock.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = tracking_uri(repo_root, configured)
    mlflow.set_tracking_uri(uri)
    _quiet()
    with store_lock(uri):
        client = mlflow.MlflowClient(tracking_uri=uri)
        exp = client.get_experiment_by_name(name)
        if exp is None:
            location = (Path(repo_root).resolve() / "mlartifacts" / name).as_uri()
            try:
                return client.create_experiment(name, artifact_location=location)
            except MlflowException:  # another backend (no lock there): created concurrently in the meantime
                exp = client.get_experiment_by_name(name)
                if exp is None:
                    raise
        if exp.lifecycle_stage == "deleted":
            client.restore_experiment(exp.experiment_id)
        return exp.experiment_id


def init_store(repo_root: Path, cfg: TrackingConfig) -> str:
    """Create (migrate) the tracking store and the experiment once, before stages run in parallel."""
    return ensure_experiment(cfg.experiment, repo_root, cfg.tracking_uri)


def git_commit(repo_root: Path) -> str:
    """HEAD of the repository at repo_root, with '-dirty' if tracked files changed; 'unknown' outside git."""
    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", *args], cwd=repo_root, capture_output=True, text=True, timeout=20)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return "unknown"
        dirty = git("diff", "--quiet", "HEAD").returncode == 1
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + ("-dirty" if dirty else "")


def flatten(d: Mapping[str, Any], sep: str = ".", prefix: str = "") -> dict[str, Any]:
    """Flatten nested mappings into one level with `sep`-joined keys."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, sep, key))
        else:
            out[key] = v
    return out


def _number(v: Any) -> float | None:
    if isinstance(v, numbers.Real):
        return float(v)
    item = getattr(v, "item", None)  # numpy / torch scalars and one-element arrays
    if callable(item):
        try:
            x = item()
        except (TypeError, ValueError, RuntimeError):
            return None
        return float(x) if isinstance(x, numbers.Real) else None
    return None


def process_start(pid: int) -> str | None:
    """Start time of a live process (clock ticks since boot; '' where there is no /proc); None if gone or a zombie."""
    if not Path("/proc/self/stat").exists():  # no /proc (macOS): only whether the pid exists
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return ""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()  # after the name (may hold spaces)
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def process_tags() -> dict[str, str]:
    """Tags naming this process (host, pid, start time), so a later run can tell whether it is gone."""
    pid = os.getpid()
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(pid), PROCESS_START_TAG: process_start(pid) or ""}


def _gone(run: Any, now_ms: int) -> str | None:
    """Why the process of a RUNNING run is known to be gone (None when it may still run)."""
    tags = run.data.tags
    if tags.get(HOST_TAG) == socket.gethostname() and tags.get(PID_TAG, "").isdigit():  # this host's: ask it
        started = process_start(int(tags[PID_TAG]))
        if started is None or tags.get(PROCESS_START_TAG, "") not in ("", started):
            return f"its process {tags[PID_TAG]} on {tags[HOST_TAG]} is gone"
        return None
    age_s = (now_ms - (run.info.start_time or now_ms)) / 1000  # another host's (or an untagged) run: only its age
    if age_s > STALE_AFTER_S:
        return f"RUNNING for {age_s / 3600:.0f} h, more than {STALE_AFTER_S / 3600:.0f} h"
    return None


def close_stale_runs(client: MlflowClient, experiment_id: str, match: Mapping[str, str | None]) -> list[str]:
    """Mark KILLED the RUNNING runs whose tags equal `match` (None: tag absent) and whose process is gone."""
    clauses = ["attributes.status = 'RUNNING'"]
    clauses += [f"tags.`{k}` = '{v}'" for k, v in match.items() if v is not None and "'" not in v]
    now_ms = int(time.time() * 1000)
    closed = []
    for run in client.search_runs([experiment_id], " and ".join(clauses), max_results=1000):
        if any(run.data.tags.get(k) != v for k, v in match.items()):
            continue
        reason = _gone(run, now_ms)
        if reason is not None:
            client.set_tag(run.info.run_id, KILLED_TAG, reason)
            client.set_terminated(run.info.run_id, status="KILLED")
            _log.warning("MLflow run %s (%s) left RUNNING: marked KILLED, %s", run.info.run_id,
                         run.info.run_name, reason)
            closed.append(run.info.run_id)
    return closed


class StageRun:
    """Handle of an MLflow run of one stage; every call logs to that run explicitly (thread-safe)."""

    def __init__(self, client: MlflowClient, run_id: str) -> None:
        self.client = client
        self.run_id = run_id

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log numeric values (nested mappings flatten to 'a/b' keys; non-numeric values are skipped)."""
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [(k, _number(v)) for k, v in flatten(metrics, sep="/").items()]
        batch = [Metric(k, x, now, step or 0) for k, x in items if x is not None]
        for i in range(0, len(batch), _BATCH * 10):
            self.client.log_batch(self.run_id, metrics=batch[i:i + _BATCH * 10])

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log params flattened to dotted keys, values as strings of at most 500 characters."""
        from mlflow.entities import Param

        batch = [Param(k, str(v)[:PARAM_MAX_CHARS]) for k, v in flatten(params).items()]
        for i in range(0, len(batch), _BATCH):
            self.client.log_batch(self.run_id, params=batch[i:i + _BATCH])

    def log_figure(self, fig: Any, name: str) -> None:
        """Log a matplotlib (or plotly) figure as artifact file `name` (e.g. 'plots/loss.png')."""
        self.client.log_figure(self.run_id, fig, name)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy a local file or folder into the run's artifacts."""
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def log_image(self, image: Any, name: str) -> None:
        """Log an (H, W, 3) uint8 array as image artifact file `name` (e.g. 'open_loop.png')."""
        self.client.log_image(self.run_id, image, artifact_file=name)

    def log_dict(self, d: Mapping[str, Any], name: str) -> None:
        """Log a mapping as a JSON (or YAML, by extension) artifact file `name`."""
        self.client.log_dict(self.run_id, dict(d), name)


@contextmanager
def stage_run(stage: str, *, repo_root: Path, cfg: TrackingConfig, params: Mapping[str, Any],
              skill: str | None = None, seed: int | None = None, params_hash: str = "") -> Iterator[StageRun]:
    """Run a stage in an MLflow run named as DVC names it ('stage', 'stage@skill', 'stage@skill-seed').

    The run ends FAILED if the body raises. Earlier runs of the same stage, skill and seed left RUNNING by a
    process that is gone (killed) are marked KILLED first.
    """
    import mlflow

    experiment_id = ensure_experiment(cfg.experiment, repo_root, cfg.tracking_uri)
    client = open_store(tracking_uri(repo_root, cfg.tracking_uri))
    tags = {
        **process_tags(),
        "diwa.stage": stage,
        "diwa.git_commit": git_commit(repo_root),
        "diwa.params_hash": params_hash,
        "diwa.pipeline_run_id": os.environ.get("DIWA_PIPELINE_RUN_ID") or uuid.uuid4().hex,
    }
    if skill:
        tags["diwa.skill"] = skill
    if seed is not None:
        tags["diwa.seed"] = str(seed)
    parent = os.environ.get("DIWA_PARENT_RUN_ID")
    if parent:
        tags["mlflow.parentRunId"] = parent
    run_name = f"{stage}@{skill}" if skill else stage
    if seed is not None:
        run_name += f"-{seed}"
    close_stale_runs(client, experiment_id, {"diwa.stage": stage, "diwa.skill": skill or None,
                                             "diwa.seed": None if seed is None else str(seed)})
    run = client.create_run(experiment_id, tags=tags, run_name=run_name)
    handle = StageRun(client, run.info.run_id)
    # Also make it this thread's active run, so mlflow.log_* / mlflow.pytorch work inside the stage.
    activated = mlflow.active_run() is None
    if activated:
        mlflow.start_run(run_id=handle.run_id)
    start, status = time.perf_counter(), "FINISHED"
    try:
        handle.log_params(params)
        yield handle
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    except BaseException:
        status = "FAILED"
        raise
    finally:
        try:
            handle.log_metrics({"wall_time_s": time.perf_counter() - start})
        finally:
            active = mlflow.active_run()
            if activated and active is not None and active.info.run_id == handle.run_id:
                mlflow.end_run(status=status)
            else:
                client.set_terminated(handle.run_id, status=status)


def log_rollout(repo_root: Path, cfg: TrackingConfig, *, skill: str, params: Mapping[str, Any],
                metrics: Mapping[str, Any], episodes: Mapping[str, Any], files: Sequence[Path] = ()) -> str:
    """A finished MLflow run `rollout@<skill>` with a watched policy's params, metrics, per-episode outcomes
    (rollout/episodes.json) and `files` (its video) under rollout/; returns its run id."""
    experiment_id = ensure_experiment(cfg.experiment, repo_root, cfg.tracking_uri)
    client = open_store(tracking_uri(repo_root, cfg.tracking_uri))
    tags = {**process_tags(), "diwa.run_kind": ROLLOUT_KIND, "diwa.skill": skill,
            "diwa.git_commit": git_commit(repo_root)}
    run = client.create_run(experiment_id, tags=tags, run_name=f"rollout@{skill}")
    handle, status = StageRun(client, run.info.run_id), "FAILED"
    try:
        handle.log_params(params)
        handle.log_metrics(metrics)
        handle.log_dict(episodes, "rollout/episodes.json")
        for path in files:
            handle.log_artifact(path, "rollout")
        status = "FINISHED"
    finally:
        client.set_terminated(handle.run_id, status=status)
    return handle.run_id

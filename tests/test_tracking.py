"""MLflow tracking: URIs, experiments, stage runs with tags, params, metrics and statuses."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mlflow
import pytest

from conftest import Phase
from diwa.config import TrackingConfig
from diwa.tracking import (HOST_TAG, KILLED_TAG, PID_TAG, PROCESS_START_TAG, STALE_AFTER_S, close_stale_runs,
                           ensure_experiment, flatten, init_store, process_tags, stage_run, tracking_uri)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # SQLAlchemy warnings inside MLflow
CFG = TrackingConfig(experiment="diwa-test", tracking_uri=None, log_every=1)

# One stage run in its own process: heavy imports first, then wait for the start signal, so processes race.
STAGE_PROCESS = '''
import sys, time
from pathlib import Path
import mlflow.store.tracking.sqlalchemy_store  # noqa: F401
from diwa.config import TrackingConfig
from diwa.tracking import stage_run
root, name, hold = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
(root / f"ready-{name}").touch()
while not (root / "go").exists():
    time.sleep(0.005)
with stage_run("race", repo_root=root, cfg=TrackingConfig(experiment="diwa-race"), params={}, skill=name):
    (root / f"running-{name}").touch()
    time.sleep(hold)
'''


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One repo dir per module, so the SQLite migration runs once."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("MLFLOW_TRACKING_URI", raising=False)
        root = tmp_path_factory.mktemp("repo")
        init_store(root, CFG)
        yield root


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("MLFLOW_TRACKING_URI", "DIWA_PIPELINE_RUN_ID", "DIWA_PARENT_RUN_ID"):
        monkeypatch.delenv(var, raising=False)


def _client(repo: Path) -> mlflow.MlflowClient:
    return mlflow.MlflowClient(tracking_uri=f"sqlite:///{repo.resolve()}/mlflow.db")


def _stage_process(root: Path, name: str, hold_s: float = 0.0,
                   environ: Mapping[str, str] | None = None) -> subprocess.Popen[str]:
    env = {k: v for k, v in (os.environ if environ is None else environ).items() if k != "MLFLOW_TRACKING_URI"}
    return subprocess.Popen([sys.executable, "-c", STAGE_PROCESS, str(root), name, str(hold_s)],
                            env={**env, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _wait_for(path: Path, procs: list[subprocess.Popen[str]], timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert all(p.poll() is None for p in procs), [p.communicate()[0] for p in procs if p.poll() is not None]
        assert time.monotonic() < deadline, f"no {path.name} after {timeout_s} s"
        time.sleep(0.05)


def _race_runs(root: Path) -> list[mlflow.entities.Run]:
    client = _client(root)
    return client.search_runs([client.get_experiment_by_name("diwa-race").experiment_id])


def test_tracking_uri_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert tracking_uri(tmp_path, None) == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    assert tracking_uri(tmp_path, None).startswith("sqlite:////")
    assert tracking_uri(tmp_path, "http://host:5000") == "http://host:5000"
    assert tracking_uri(tmp_path, "sqlite:///rel.db") == f"sqlite:///{tmp_path.resolve()}/rel.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////elsewhere/x.db")
    assert tracking_uri(tmp_path, "http://host:5000") == "sqlite:////elsewhere/x.db"


def test_experiment_created_once_with_artifact_location(repo: Path) -> None:
    assert (repo / "mlflow.db").exists()
    exp_id = ensure_experiment(CFG.experiment, repo)
    assert ensure_experiment(CFG.experiment, repo) == exp_id
    exp = _client(repo).get_experiment(exp_id)
    assert exp.artifact_location == (repo.resolve() / "mlartifacts" / CFG.experiment).as_uri()


def test_stage_run_tags_params_metrics(repo: Path) -> None:
    params = {"policy": {"lr": 1e-4, "hidden": [256, 256]}, "seed": 0, "long": "x" * 900}
    with stage_run("pretrain_policy", repo_root=repo, cfg=CFG, params=params, skill="open_drawer",
                   params_hash="abc123") as run:
        run.log_metrics({"loss": 0.5, "eval": {"success": 0.25, "name": "skip me"}, "none": None}, step=3)
        run.log_metrics({"loss": 0.25}, step=4)
        run.log_dict({"a": 1}, "summary.json")
    got = _client(repo).get_run(run.run_id)
    assert got.info.status == "FINISHED"
    assert got.info.run_name == "pretrain_policy@open_drawer"
    tags = got.data.tags
    assert tags["diwa.stage"] == "pretrain_policy"
    assert tags["diwa.skill"] == "open_drawer"
    assert tags["diwa.params_hash"] == "abc123"
    assert len(tags["diwa.pipeline_run_id"]) == 32
    assert tags["diwa.git_commit"] == "unknown"  # the repo fixture is a plain folder, not a git checkout
    assert "mlflow.parentRunId" not in tags
    p = got.data.params
    assert p["policy.lr"] == "0.0001" and p["policy.hidden"] == "[256, 256]" and p["seed"] == "0"
    assert len(p["long"]) == 500
    m = got.data.metrics
    assert m["loss"] == 0.25 and m["eval/success"] == 0.25
    assert "eval/name" not in m and "none" not in m
    assert 0 < m["wall_time_s"] < 120
    history = _client(repo).get_metric_history(run.run_id, "loss")
    assert [(h.step, h.value) for h in history] == [(3, 0.5), (4, 0.25)]
    assert "summary.json" in [a.path for a in _client(repo).list_artifacts(run.run_id)]
    assert mlflow.active_run() is None


def test_run_name_without_skill_and_env_ids(repo: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    client = _client(repo)
    exp_id = client.get_experiment_by_name(CFG.experiment).experiment_id
    parent = client.create_run(exp_id, run_name="pipeline").info.run_id
    monkeypatch.setenv("DIWA_PIPELINE_RUN_ID", "pipe-42")
    monkeypatch.setenv("DIWA_PARENT_RUN_ID", parent)
    with stage_run("train_world_model", repo_root=repo, cfg=CFG, params={}) as run:
        pass
    got = client.get_run(run.run_id)
    assert got.info.run_name == "train_world_model"
    assert "diwa.skill" not in got.data.tags
    assert got.data.tags["diwa.pipeline_run_id"] == "pipe-42"
    assert got.data.tags["mlflow.parentRunId"] == parent
    client.set_terminated(parent)


def test_git_commit_is_head_with_dirty_suffix_and_unknown_outside_git(tmp_path: Path) -> None:
    import subprocess

    from diwa.tracking import git_commit

    def git(*args: str) -> str:
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path / "g",
                              check=True, capture_output=True, text=True).stdout.strip()

    (tmp_path / "g").mkdir()
    (tmp_path / "plain").mkdir()
    git("init", "-q")
    (tmp_path / "g" / "a.txt").write_text("one")
    git("add", "a.txt")
    git("commit", "-qm", "first")
    head = git("rev-parse", "HEAD")
    assert len(head) == 40 and git_commit(tmp_path / "g") == head
    (tmp_path / "g" / "a.txt").write_text("two")  # a tracked file changed
    assert git_commit(tmp_path / "g") == f"{head}-dirty"
    assert git_commit(tmp_path / "plain") == "unknown"


def test_concurrent_ensure_experiment(repo: Path) -> None:
    with ThreadPoolExecutor(4) as pool:
        ids = list(pool.map(lambda _: ensure_experiment("diwa-concurrent", repo), range(4)))
    assert len(set(ids)) == 1
    assert _client(repo).get_experiment(ids[0]).name == "diwa-concurrent"  # the one experiment, really created


def test_log_figure(repo: Path) -> None:
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    with stage_run("report", repo_root=repo, cfg=CFG, params={}) as run:
        run.log_figure(fig, "plots/line.png")
    plt.close(fig)
    paths = [a.path for a in _client(repo).list_artifacts(run.run_id, "plots")]
    assert paths == ["plots/line.png"]


def test_exception_marks_run_failed(repo: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with stage_run("finetune", repo_root=repo, cfg=CFG, params={"a": 1}, skill="turn_on_led") as run:
            raise RuntimeError("boom")
    got = _client(repo).get_run(run.run_id)
    assert got.info.status == "FAILED"
    assert "wall_time_s" in got.data.metrics
    assert mlflow.active_run() is None


def test_env_tracking_uri_overrides_default(repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{repo.resolve()}/mlflow.db")
    with stage_run("evaluate", repo_root=tmp_path, cfg=CFG, params={}) as run:
        run.log_metrics({"success_rate": 1.0})
    assert not (tmp_path / "mlflow.db").exists()
    assert _client(repo).get_run(run.run_id).data.metrics["success_rate"] == 1.0


def test_flatten() -> None:
    assert flatten({"a": {"b": 1, "c": {"d": 2}}, "e": 3}) == {"a.b": 1, "a.c.d": 2, "e": 3}
    assert flatten({"a": {"b": 1}}, sep="/") == {"a/b": 1}


def _race(tmp_path: Path, phase: Phase) -> list[tuple[int, str]]:
    """Four stage processes started at once on a store none has created yet, in the background while the other
    tests run: each one's exit status and output."""
    procs = [_stage_process(tmp_path, f"s{i}", environ=phase.environ) for i in range(4)]
    try:
        for i in range(4):
            _wait_for(tmp_path / f"ready-s{i}", procs)
        (tmp_path / "go").touch()  # all four create the store at once
        outputs = [p.communicate(timeout=180)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return [(p.returncode, out) for p, out in zip(procs, outputs)]


@pytest.mark.background.with_args(_race)
def test_processes_starting_at_once_on_a_fresh_sqlite_store_all_log_their_run(background: Phase) -> None:
    failed = [out.strip().splitlines()[-3:] for rc, out in background.result() if rc != 0]
    assert not failed, failed
    runs = _race_runs(background.work)
    assert sorted(r.info.run_name for r in runs) == [f"race@s{i}" for i in range(4)]
    assert {r.info.status for r in runs} == {"FINISHED"}


def test_a_killed_stage_run_is_marked_killed_by_the_next_run_but_a_running_sibling_is_not(tmp_path: Path) -> None:
    (tmp_path / "go").touch()
    proc = _stage_process(tmp_path, "s0", hold_s=300)
    try:
        _wait_for(tmp_path / "running-s0", [proc])
        cfg = TrackingConfig(experiment="diwa-race")
        with stage_run("race", repo_root=tmp_path, cfg=cfg, params={}, skill="s0"):  # the sibling still runs
            pass
        (sibling,) = [r for r in _race_runs(tmp_path) if r.data.tags[PID_TAG] == str(proc.pid)]
        assert sibling.info.status == "RUNNING"
        assert sibling.data.tags[HOST_TAG] == socket.gethostname()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with stage_run("race", repo_root=tmp_path, cfg=TrackingConfig(experiment="diwa-race"), params={}, skill="s0"):
        pass
    runs = _race_runs(tmp_path)
    killed = _client(tmp_path).get_run(sibling.info.run_id)
    assert killed.info.status == "KILLED" and killed.info.end_time is not None
    assert f"its process {proc.pid} on " in killed.data.tags[KILLED_TAG]
    assert sorted(r.info.status for r in runs) == ["FINISHED", "FINISHED", "KILLED"]


def test_close_stale_runs_touches_only_matching_runs_whose_process_is_gone(repo: Path) -> None:
    client = _client(repo)
    exp_id = client.get_experiment_by_name(CFG.experiment).experiment_id
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True).stdout.strip()
    here, now_ms = process_tags(), int(time.time() * 1000)

    def running(name: str, skill: str | None = "s", start_ms: int | None = None, **process: str) -> str:
        tags = {"diwa.stage": "stale", **({"diwa.skill": skill} if skill else {}), **process}
        return client.create_run(exp_id, run_name=name, tags=tags, start_time=start_ms).info.run_id

    ids = {"dead": running("dead", **{**here, PID_TAG: dead, PROCESS_START_TAG: ""}),
           "reused pid": running("reused pid", **{**here, PROCESS_START_TAG: "1"}),
           "alive": running("alive", **here),
           "other skill": running("other skill", skill="t", **{**here, PID_TAG: dead}),
           "no skill": running("no skill", skill=None, **{**here, PID_TAG: dead}),
           "other host": running("other host", **{**here, HOST_TAG: "elsewhere.invalid", PID_TAG: dead}),
           "untagged": running("untagged"),
           "ancient": running("ancient", start_ms=now_ms - (STALE_AFTER_S + 3600) * 1000,
                              **{**here, HOST_TAG: "elsewhere.invalid"}),
           "ancient here": running("ancient here", start_ms=now_ms - (STALE_AFTER_S + 3600) * 1000, **here)}
    closed = close_stale_runs(client, exp_id, {"diwa.stage": "stale", "diwa.skill": "s", "diwa.seed": None})
    status = {name: client.get_run(run_id).info.status for name, run_id in ids.items()}
    assert sorted(closed) == sorted(ids[n] for n in ("dead", "reused pid", "ancient"))
    assert status == {"dead": "KILLED", "reused pid": "KILLED", "alive": "RUNNING", "other skill": "RUNNING",
                      "no skill": "RUNNING", "other host": "RUNNING", "untagged": "RUNNING", "ancient": "KILLED",
                      "ancient here": "RUNNING"}  # this host's process still runs: its age does not matter
    assert "more than 168 h" in client.get_run(ids["ancient"]).data.tags[KILLED_TAG]
    for run_id in ids.values():
        client.set_terminated(run_id)

"""MLflow tracking: URIs, experiments, stage runs with tags, params, metrics and statuses."""
from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mlflow
import pytest

from diwa.config import TrackingConfig
from diwa.tracking import ensure_experiment, flatten, init_store, stage_run, tracking_uri

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # SQLAlchemy warnings inside MLflow
CFG = TrackingConfig(experiment="diwa-test", tracking_uri=None, log_every=1)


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

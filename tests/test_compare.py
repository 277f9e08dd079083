"""`diwa compare` over pipeline runs in MLflow, and policy registration with the `champion` alias."""
from __future__ import annotations

import csv
import io
import json
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import REPO
from diwa.cli_orchestration import main
from diwa.compare import (CompareError, column_of, compare, load_policy_state_dict, register_policy,
                          search_pipeline_runs, snapshot_key)
from diwa.config import TrackingConfig
from diwa.tracking import stage_run

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipelines.dag import DagStage  # noqa: E402
from pipelines.params import apply_params_set  # noqa: E402
from pipelines.runs import finish_parent_run, start_parent_run  # noqa: E402

SKILLS = ("open_drawer", "turn_on_led")
DAG = [DagStage(f"collect_demos@{s}", "true", metrics=(f"data/metrics/demos/{s}.json",)) for s in SKILLS]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One MLflow SQLite store for this module (creating one costs seconds); tests use their own experiments."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        yield uri


def fake_flow_run(root: Path, pid: str, episodes: int, success: dict[str, float],
                  monkeypatch: pytest.MonkeyPatch) -> str:
    """What the flow records for one pipeline run: a parent run and one child run per demo stage."""
    apply_params_set(root / "params.yaml", [f"demos.episodes={episodes}"])
    cfg = TrackingConfig()
    parent = start_parent_run(root, cfg, pid, {})
    for key, value in parent.env.items():
        monkeypatch.setenv(key, value)
    for skill, rate in success.items():
        metrics = {"episodes": episodes, "expert_success_rate": rate}
        section = {"seed": 0, "demos": {"episodes": episodes, "max_steps": 72}}
        with stage_run("collect_demos", repo_root=root, cfg=cfg, params=section, skill=skill) as run:
            run.log_metrics(metrics)
        path = root / f"data/metrics/demos/{skill}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(metrics))
    finish_parent_run(parent, root, DAG, {s.name: "ran" for s in DAG}, "fp", "FINISHED")
    return parent.run_id


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory, store: str) -> Path:
    """Two pipeline runs that differ in demos.episodes (2 vs 5) only; returns the repo root."""
    root = tmp_path_factory.mktemp("repo")
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    with pytest.MonkeyPatch.context() as mp:
        fake_flow_run(root, "run-two-episodes", 2, {"open_drawer": 0.5, "turn_on_led": 1.0}, mp)
        fake_flow_run(root, "run-five-episodes", 5, {"open_drawer": 0.9, "turn_on_led": 0.8}, mp)
    return root


def test_snapshot_keys_round_trip_to_columns() -> None:
    assert snapshot_key("collect_demos@open_drawer", "expert_success_rate") == \
        "collect_demos:open_drawer/expert_success_rate"
    assert column_of("collect_demos:open_drawer/expert_success_rate") == "collect_demos@open_drawer/expert_success_rate"
    assert column_of("collect_play/object_motion_fraction/drawer") == "collect_play/object_motion_fraction/drawer"


def test_compare_shows_the_differing_param_and_metrics_side_by_side(
        two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    main(["compare", "--params", params, "--json", "--sort", "expert_success_rate"])
    records = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in records] == ["run-five-episodes", "run-two-episodes"]  # mean 0.85 > 0.75
    assert [r["demos.episodes"] for r in records] == ["5", "2"]
    assert [r["collect_demos@open_drawer/expert_success_rate"] for r in records] == [0.9, 0.5]
    assert [r["collect_demos@turn_on_led/expert_success_rate"] for r in records] == [0.8, 1.0]
    assert [r["mean/expert_success_rate"] for r in records] == pytest.approx([0.85, 0.75])
    assert not {"seed", "demos.max_steps", "play.episodes"} & set(records[0])  # equal params are not shown
    assert all(r["status"] == "FINISHED" and r["pipeline/stages_ran"] == 2 for r in records)

    main(["compare", "--params", params, "--sort", "collect_demos@open_drawer/expert_success_rate",
          "--ascending", "--metrics", "*expert_success_rate"])
    table = capsys.readouterr().out
    assert "sorted by collect_demos@open_drawer/expert_success_rate" in table
    assert "run-two-epis" in table.splitlines()[2] and table.index("run-two-epis") < table.index("run-five-epi")
    row = next(line for line in table.splitlines() if "demos.episodes" in line)
    assert row.split()[-5:] == ["│", "2", "│", "5", "│"]
    row = next(line for line in table.splitlines() if line.startswith("│ collect_demos@open_drawer/expert_"))
    assert row.split()[-5:] == ["│", "0.5", "│", "0.9", "│"]
    assert "pipeline/wall_time_s" not in table  # --metrics chose the columns

    main(["compare", "--params", params, "--csv", "--metrics", "collect_demos@turn_on_led/*"])
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert list(rows[0]) == ["run_id", "start_time", "status", "git_commit", "demos.episodes",
                             "collect_demos@turn_on_led/episodes", "collect_demos@turn_on_led/expert_success_rate",
                             "collect_demos@turn_on_led/wall_time_s"]
    assert [(r["run_id"], r["demos.episodes"], r["collect_demos@turn_on_led/expert_success_rate"]) for r in rows] == \
        [("run-five-episodes", "5", "0.8"), ("run-two-episodes", "2", "1.0")]  # newest first without --sort

    main(["compare", "--params", params, "--json", "--filter", "params.`demos.episodes` = '2'"])
    assert [r["run_id"] for r in json.loads(capsys.readouterr().out)] == ["run-two-episodes"]


def test_compare_errors_are_one_line(two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    for args, message in ((["--sort", "nope"], "error: --sort 'nope': no such metric (metrics: episodes, "),
                          (["--experiment", "nope"], "error: no MLflow experiment named 'nope'"),
                          (["--filter", "params.x ="], "error: --filter 'params.x =': "),
                          (["--limit", "0"], "error: --limit: must be at least 1")):
        with pytest.raises(SystemExit) as exit_info:
            main(["compare", "--params", params, *args])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1, err


def test_parentless_runs_group_by_pipeline_id_and_a_retried_stage_keeps_its_success(
        tmp_path: Path, store: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import mlflow

    cfg = TrackingConfig(experiment="parentless")
    monkeypatch.setenv("DIWA_PIPELINE_RUN_ID", "make-repro")
    with pytest.raises(RuntimeError), stage_run("collect_play", repo_root=tmp_path, cfg=cfg, params={"seed": 0}):
        raise RuntimeError("crashed on the first attempt")
    with stage_run("collect_play", repo_root=tmp_path, cfg=cfg, params={"seed": 0}) as run:
        run.log_metrics({"frames": 120})
    client = mlflow.MlflowClient(tracking_uri=store)
    (only,) = search_pipeline_runs(client, "parentless")
    assert only.pipeline_run_id == "make-repro" and only.status == "FINISHED" and only.stages == ["collect_play"]
    assert only.metrics["collect_play/frames"] == 120
    assert compare([only]).param_columns == []  # a single run differs from nothing
    with pytest.raises(CompareError, match="no such metric"):
        compare([only], sort="success_rate")


def test_register_policy_moves_champion_only_when_success_beats_it(tmp_path: Path, store: str) -> None:
    import mlflow
    import torch

    client = mlflow.MlflowClient(tracking_uri=store)
    experiment = client.create_experiment("policies", artifact_location=(tmp_path / "artifacts").as_uri())
    versions = []
    for seed, success in ((0, 0.5), (1, 0.4), (2, 0.7), (3, 0.7)):
        torch.manual_seed(seed)
        state = torch.nn.Linear(3, 2).state_dict()
        path = tmp_path / f"policy-{seed}" / "finetuned.pt"
        path.parent.mkdir()
        torch.save(state, path)
        run = client.create_run(experiment)
        client.log_artifact(run.info.run_id, str(path), "policy")
        versions.append(register_policy(client, run_id=run.info.run_id, artifact_path="policy/finetuned.pt",
                                        name="diwa-open_drawer", success_rate=success, code_version=f"abc{seed}"))
    assert [(v.version, v.champion, v.previous_champion) for v in versions] == \
        [("1", True, None), ("2", False, "1"), ("3", True, "1"), ("4", False, "3")]  # a tie does not win
    loaded, mv = load_policy_state_dict(client, "diwa-open_drawer")
    assert str(mv.version) == "3" and mv.tags["diwa.code_version"] == "abc2" and mv.tags["diwa.success_rate"] == "0.7"
    torch.manual_seed(2)
    expected = torch.nn.Linear(3, 2).state_dict()
    assert loaded.keys() == expected.keys() and all(torch.equal(loaded[k], expected[k]) for k in expected)

    with pytest.raises(CompareError, match="has no artifact 'policy/missing.pt'"):
        register_policy(client, run_id=run.info.run_id, artifact_path="policy/missing.pt", name="diwa-open_drawer",
                        success_rate=0.9, code_version="x")
    with pytest.raises(CompareError, match="success_rate: must be in \\[0, 1\\]"):
        register_policy(client, run_id=run.info.run_id, artifact_path="policy/finetuned.pt", name="diwa-open_drawer",
                        success_rate=90, code_version="x")

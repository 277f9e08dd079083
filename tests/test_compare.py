"""`diwa compare` over pipeline runs in MLflow, and policy registration with the `champion` alias."""
from __future__ import annotations

import csv
import io
import json
import shutil
import sys
from collections.abc import Iterator, Mapping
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
REPORT_DAG = [*DAG, DagStage("report", "true", metrics=("data/report/summary.json",))]
HEADLINE = ["report/mean_base", "report/mean_finetuned", "report/mean_difference",
            "report/open_drawer/base", "report/open_drawer/finetuned", "report/turn_on_led/base",
            "report/turn_on_led/finetuned", "train_world_model/val_loss"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One MLflow SQLite store for this module (creating one costs seconds); tests use their own experiments."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        yield uri


def _log(root: Path, cfg: TrackingConfig, stage: str, metrics: Mapping[str, float], **names: object) -> None:
    """One stage run of the current pipeline run that logs `metrics`."""
    with stage_run(stage, repo_root=root, cfg=cfg, params={"seed": 0}, **names) as run:  # type: ignore[arg-type]
        run.log_metrics(dict(metrics))


def fake_flow_run(root: Path, pid: str, episodes: int, success: dict[str, float], monkeypatch: pytest.MonkeyPatch,
                  evaluation: dict[str, tuple[float, float]] | None = None, report: str | None = "stage",
                  val_loss: float | None = None, experiment: str = "diwa") -> str:
    """What the flow records for one pipeline run: a parent run, one child run per demo stage and, if given, the
    world model's, the evaluations' (base, fine-tuned success per skill) and the report (its own run, or only
    the parent's snapshot of summary.json as when DVC skipped it)."""
    apply_params_set(root / "params.yaml", [f"demos.episodes={episodes}"])
    cfg = TrackingConfig(experiment=experiment)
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
    if val_loss is not None:
        _log(root, cfg, "train_world_model", {"val_loss": val_loss, "steps": 10})
    for skill, (base, tuned) in (evaluation or {}).items():
        _log(root, cfg, "evaluate", {"base/success_rate": base, "base/seconds": 1.5, "finetuned/success_rate": tuned,
                                     "difference": tuned - base}, skill=skill, seed=0)
    summary = (root / "data/report/summary.json")
    summary.unlink(missing_ok=True)
    if evaluation and report:
        means = {"mean_base": sum(b for b, _ in evaluation.values()) / len(evaluation),
                 "mean_finetuned": sum(f for _, f in evaluation.values()) / len(evaluation)}
        means["mean_difference"] = means["mean_finetuned"] - means["mean_base"]
        summary.parent.mkdir(parents=True, exist_ok=True)
        summary.write_text(json.dumps({**means, "skills": {s: {"base": {"success_rate": b, "episodes": 50},
                                                               "finetuned": {"success_rate": f, "episodes": 50}}
                                                           for s, (b, f) in evaluation.items()}}))
        if report == "stage":
            _log(root, cfg, "report", {**means, **{f"{s}/base": b for s, (b, _) in evaluation.items()},
                                       **{f"{s}/finetuned": f for s, (_, f) in evaluation.items()}})
    finish_parent_run(parent, root, REPORT_DAG, {s.name: "ran" for s in DAG}, "fp", "FINISHED")
    return parent.run_id


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory, store: str) -> Path:
    """Two pipeline runs that differ in demos.episodes (2 vs 5) only; returns the repo root."""
    root = tmp_path_factory.mktemp("repo")
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    with pytest.MonkeyPatch.context() as mp:
        fake_flow_run(root, "run-two-episodes", 2, {"open_drawer": 0.5, "turn_on_led": 1.0}, mp,
                      evaluation={"open_drawer": (0.2, 0.4), "turn_on_led": (0.6, 0.6)}, val_loss=0.25)
        fake_flow_run(root, "run-five-episodes", 5, {"open_drawer": 0.9, "turn_on_led": 0.8}, mp,
                      evaluation={"open_drawer": (0.3, 0.7), "turn_on_led": (0.5, 0.9)}, val_loss=0.125)
    return root


def test_snapshot_keys_round_trip_to_columns() -> None:
    assert snapshot_key("collect_demos@open_drawer", "expert_success_rate") == \
        "collect_demos:open_drawer/expert_success_rate"
    assert column_of("collect_demos:open_drawer/expert_success_rate") == "collect_demos@open_drawer/expert_success_rate"
    assert column_of("collect_play/object_motion_fraction/drawer") == "collect_play/object_motion_fraction/drawer"


def test_compare_shows_only_the_headline_metrics_and_the_differing_params_by_default(
        two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    main(["compare", "--params", params, "--json"])
    records = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in records] == ["run-five-episodes", "run-two-episodes"]  # newest first
    assert list(records[0]) == ["run_id", "start_time", "status", "git_commit", "demos.episodes", *HEADLINE]
    assert [r[c] for r in records for c in HEADLINE] == pytest.approx(
        [0.4, 0.8, 0.4, 0.3, 0.7, 0.5, 0.9, 0.125] + [0.4, 0.5, 0.1, 0.2, 0.4, 0.6, 0.6, 0.25])

    main(["compare", "--params", params])
    out = capsys.readouterr().out
    rows = [line.split()[1] for line in out.splitlines() if line.startswith("│ ")]
    assert rows == ["start_time", "status", "git_commit", "demos.episodes", *HEADLINE]
    main(["compare", "--params", params, "--all", "--json"])
    everything = [c for c in json.loads(capsys.readouterr().out)[0] if "/" in c]
    assert f"{len(everything) - len(HEADLINE)} more metric columns: --all shows them all" in out


def test_compare_all_brings_back_every_stage_metric(two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    main(["compare", "--params", params, "--csv", "--all"])
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    columns = list(rows[0])[5:]
    assert set(HEADLINE) < set(columns) and columns == sorted(columns)
    assert {"collect_demos@open_drawer/expert_success_rate", "evaluate@open_drawer-0/base/seconds",
            "evaluate@turn_on_led-0/finetuned/success_rate", "train_world_model/steps", "pipeline/stages_ran",
            "report/skills/open_drawer/base/episodes"} <= set(columns)
    assert [r["evaluate@open_drawer-0/finetuned/success_rate"] for r in rows] == ["0.7", "0.4"]
    main(["compare", "--params", params, "--all"])
    assert "more metric columns" not in capsys.readouterr().out  # nothing is hidden


def test_compare_shows_the_differing_param_and_metrics_side_by_side(
        two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    main(["compare", "--params", params, "--json", "--sort", "expert_success_rate", "--all"])
    records = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in records] == ["run-five-episodes", "run-two-episodes"]  # mean 0.85 > 0.75
    assert [r["demos.episodes"] for r in records] == ["5", "2"]
    assert [r["collect_demos@open_drawer/expert_success_rate"] for r in records] == [0.9, 0.5]
    assert [r["collect_demos@turn_on_led/expert_success_rate"] for r in records] == [0.8, 1.0]
    assert [r["mean/expert_success_rate"] for r in records] == pytest.approx([0.85, 0.75])
    assert not {"seed", "demos.max_steps", "play.episodes"} & set(records[0])  # equal params are not shown
    assert all(r["status"] == "FINISHED" and r["pipeline/stages_ran"] == 2 for r in records)

    main(["compare", "--params", params, "--json", "--sort", "collect_demos@open_drawer/expert_success_rate",
          "--ascending"])
    records = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in records] == ["run-two-episodes", "run-five-episodes"]
    assert list(records[0])[5:] == ["collect_demos@open_drawer/expert_success_rate", *HEADLINE]  # the sort column

    main(["compare", "--params", params, "--sort", "collect_demos@open_drawer/expert_success_rate",
          "--ascending", "--metrics", "*expert_success_rate"])
    table = capsys.readouterr().out
    assert "sorted by collect_demos@open_drawer/expert_success_rate" in table
    assert "run-two-epis" in table.splitlines()[2] and table.index("run-two-epis") < table.index("run-five-epi")
    row = next(line for line in table.splitlines() if "demos.episodes" in line)
    assert row.split()[-5:] == ["│", "2", "│", "5", "│"]
    row = next(line for line in table.splitlines() if line.startswith("│ collect_demos@open_drawer/expert_"))
    assert row.split()[-5:] == ["│", "0.5", "│", "0.9", "│"]
    assert "pipeline/wall_time_s" not in table and "report/mean_base" not in table  # --metrics chose the columns

    main(["compare", "--params", params, "--csv", "--metrics", "collect_demos@turn_on_led/*"])
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert list(rows[0]) == ["run_id", "start_time", "status", "git_commit", "demos.episodes",
                             "collect_demos@turn_on_led/episodes", "collect_demos@turn_on_led/expert_success_rate",
                             "collect_demos@turn_on_led/wall_time_s"]
    assert [(r["run_id"], r["demos.episodes"], r["collect_demos@turn_on_led/expert_success_rate"]) for r in rows] == \
        [("run-five-episodes", "5", "0.8"), ("run-two-episodes", "2", "1.0")]  # newest first without --sort

    main(["compare", "--params", params, "--json", "--filter", "params.`demos.episodes` = '2'"])
    assert [r["run_id"] for r in json.loads(capsys.readouterr().out)] == ["run-two-episodes"]
    with pytest.raises(SystemExit):  # --all and --metrics exclude each other
        main(["compare", "--params", params, "--all", "--metrics", "*"])


def test_a_skipped_report_shows_from_the_snapshot_and_a_missing_one_from_the_evaluations(
        tmp_path: Path, store: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    shutil.copy(REPO / "params.yaml", tmp_path / "params.yaml")
    params = str(tmp_path / "params.yaml")
    evaluation = {"open_drawer": (0.2, 0.4), "turn_on_led": (0.6, 0.8)}
    fake_flow_run(tmp_path, "ran-report", 2, {}, monkeypatch, evaluation=evaluation, experiment="skipped")
    fake_flow_run(tmp_path, "skipped-report", 3, {}, monkeypatch, evaluation=evaluation, report="snapshot",
                  experiment="skipped")
    main(["compare", "--params", params, "--experiment", "skipped", "--json"])
    records = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in records] == ["skipped-report", "ran-report"]
    assert list(records[0])[5:] == HEADLINE[:-1]  # no world model in these runs
    assert all([r["report/open_drawer/base"], r["report/turn_on_led/finetuned"]] == pytest.approx([0.2, 0.8])
               for r in records)

    fake_flow_run(tmp_path, "no-report", 2, {}, monkeypatch, evaluation=evaluation, report=None,
                  experiment="unreported")
    main(["compare", "--params", params, "--experiment", "unreported", "--json"])
    (record,) = json.loads(capsys.readouterr().out)
    assert list(record)[4:] == ["evaluate@open_drawer-0/base/success_rate", "evaluate@open_drawer-0/finetuned/"
                                "success_rate", "evaluate@turn_on_led-0/base/success_rate",
                                "evaluate@turn_on_led-0/finetuned/success_rate"]
    assert record["evaluate@turn_on_led-0/finetuned/success_rate"] == pytest.approx(0.8)


def test_compare_errors_are_one_line(two_runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    params = str(two_runs / "params.yaml")
    for args, message in ((["--sort", "nope"], "error: --sort 'nope': no such metric (metrics: base, difference, "
                                               "episodes, "),
                          (["--experiment", "nope"], "error: no MLflow experiment named 'nope'"),
                          (["--filter", "params.x ="], "error: --filter 'params.x =': "),
                          (["--limit", "0"], "error: --limit: must be at least 1")):
        with pytest.raises(SystemExit) as exit_info:
            main(["compare", "--params", params, *args])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1, err


def test_a_killed_flows_parent_run_is_marked_killed_when_the_next_flow_run_starts(tmp_path: Path, store: str) -> None:
    import subprocess

    import mlflow

    from diwa.tracking import PID_TAG, PROCESS_START_TAG, process_tags

    cfg = TrackingConfig(experiment="killed-flow")
    killed = start_parent_run(tmp_path, cfg, "killed", {})
    client = mlflow.MlflowClient(tracking_uri=store)
    assert client.get_run(killed.run_id).data.tags[PID_TAG] == process_tags()[PID_TAG]
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True).stdout.strip()
    client.set_tag(killed.run_id, PID_TAG, dead)  # as if a flow process that is gone had opened it
    client.set_tag(killed.run_id, PROCESS_START_TAG, "")
    sibling = start_parent_run(tmp_path, cfg, "sibling", {})  # this process: alive
    nxt = start_parent_run(tmp_path, cfg, "next", {})
    assert [client.get_run(r.run_id).info.status for r in (killed, sibling, nxt)] == ["KILLED", "RUNNING", "RUNNING"]
    for run in (sibling, nxt):
        client.set_terminated(run.run_id)


def test_compare_on_a_file_that_is_no_mlflow_store_is_a_one_line_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("not a database\n")
    for uri, message in ((f"sqlite:///{notes}", "not an MLflow store (file is not a database)"),
                         (str(notes), "a file, not an MLflow store"),
                         (notes.as_uri(), "a file, not an MLflow store"),
                         (f"sqlite:///{tmp_path / 'missing.db'}", "error: no MLflow store at ")):
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        with pytest.raises(SystemExit) as exit_info:
            main(["compare", "--params", str(tmp_path / "none.yaml")])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.startswith("error: ") and message in err, err
        assert len(err.strip().splitlines()) == 1, err
    assert notes.read_text() == "not a database\n"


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

"""The report pools every seed's evaluation per skill and gives the spread over seeds."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from diwa.errors import DataError
from stages.report import main, markdown, skill_row, summarise


def _eval(root: Path, skill: str, seed: int, base: int, tuned: int, n: int = 50) -> Path:
    path = root / f"data/metrics/eval/{skill}/seed{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    row = lambda k: {"success_rate": k / n, "successes": k, "episodes": n, "ci_low": 0.0, "ci_high": 1.0,  # noqa: E731
                     "imagination": {"imagined_success_rate": 0.9}}
    path.write_text(json.dumps({"base": row(base), "finetuned": row(tuned), "imagination_dynamics": "state"}))
    return path


def _finetune(root: Path, skill: str, seed: int, first: float, last: float) -> None:
    path = root / f"data/metrics/finetune/{skill}/seed{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"imagined_success_rate": {"first": first, "last": last}, "env_steps": 0}))


def test_two_seeds_are_pooled_per_skill_with_their_spread(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)  # +20 points
    _eval(tmp_path, "a", 1, base=20, tuned=20)  # +0
    _eval(tmp_path, "b", 0, base=25, tuned=30)
    _eval(tmp_path, "b", 1, base=25, tuned=40)
    for seed, last in ((0, 0.6), (1, 0.8)):
        _finetune(tmp_path, "a", seed, first=0.2, last=last)
    rows = {s: skill_row(tmp_path, s, [0, 1]) for s in ("a", "b")}
    a = rows["a"]
    assert a["base"]["successes"] == 30 and a["base"]["episodes"] == 100 and a["base"]["success_rate"] == 0.3
    assert a["difference"]["value"] == pytest.approx(0.1)
    # Newcombe's interval from the Wilson intervals of 30/100 and 40/100, worked by hand
    assert (a["difference"]["ci_low"], a["difference"]["ci_high"]) == pytest.approx((-0.031893, 0.227174), abs=1e-5)
    assert a["difference"]["seed_sd"] == pytest.approx(0.2 / 2 ** 0.5)  # sd of (+0.2, 0.0)
    assert a["by_seed"]["1"] == {"base": 0.4, "finetuned": 0.4, "difference": 0.0}
    assert a["imagined_at_eval"] == {"base": 0.9, "finetuned": 0.9}
    assert a["imagined_success_rate"] == pytest.approx({"first": 0.2, "last": 0.7})  # mean over seeds
    assert "imagined_success_rate" not in rows["b"]  # b has no fine-tuning metrics
    assert not {"replay", "filtered", "sensitivity", "branching"} & set(a)  # the evaluate stage no longer has them
    summary = summarise(rows)
    assert summary["mean_difference_by_seed"] == pytest.approx({"0": 0.15, "1": 0.15})
    assert summary["mean_difference_seed_sd"] == pytest.approx(0.0)
    table = markdown(summary)
    header, rule, line_a, line_b, mean = table.splitlines()[2:7]
    assert [c.strip() for c in header.strip("|").split("|")][:4] == ["skill", "base", "fine-tuned",
                                                                     "difference (95% CI)"]
    assert all(line.count("|") == 8 for line in (header, rule, line_a, line_b, mean))  # seven columns
    assert "Seeds [0, 1]" in table and "sd over seeds 14" in table
    assert "| 20% → 70% | 90% → 90% | — |" in line_a and "| — | 90% → 90% | — |" in line_b
    assert mean.startswith("| **mean** | 40% | 55% | +15 pts [") and "(pooled), sd over seeds 0 |" in mean
    assert table.rstrip().endswith("(imagination.dynamics).") and "state dynamics MLP" in table


def test_a_missing_seed_is_a_clear_error(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)
    with pytest.raises(DataError, match=r"a/seed1.json: no evaluation of a with seed 1 \(run stage evaluate@a-1\)"):
        skill_row(tmp_path, "a", [0, 1])


@pytest.mark.parametrize(("content", "message"), [
    ("", "data/metrics/eval/a/seed0.json: not valid JSON (empty or cut short); re-run stage evaluate@a-0"),
    ('{"base": {"success_rate": 0.2, "successes": 10, "epis', "not valid JSON (empty or cut short)"),
    ("[]", "data/metrics/eval/a/seed0.json: not a JSON object; re-run stage evaluate@a-0"),
    ('{"start_seeds": [1000, 1049]}', "data/metrics/eval/a/seed0.json: incomplete, no 'base.success_rate'; "
                                      "re-run stage evaluate@a-0"),
    ('{"base": {"success_rate": 0.2, "successes": 10, "episodes": 0}}', "base has 10 successes in 0 episodes"),
])
def test_a_corrupt_evaluation_is_a_one_line_error_naming_the_stage_to_rerun(
        tmp_path: Path, content: str, message: str) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20).write_text(content)
    with pytest.raises(DataError) as info:
        skill_row(tmp_path, "a", [0])
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_corrupt_finetune_file_names_the_finetune_stage(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)
    _finetune(tmp_path, "a", 0, first=0.2, last=0.6)
    (tmp_path / "data/metrics/finetune/a/seed0.json").write_text('{"env_steps": 0}')
    with pytest.raises(DataError, match="finetune/a/seed0.json: incomplete, no 'imagined_success_rate.first'; "
                                        "re-run stage finetune@a-0"):
        skill_row(tmp_path, "a", [0])


def test_the_stage_prints_a_missing_evaluation_as_one_error_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import stages.report

    params = tmp_path / "params.yaml"
    params.write_text((Path(stages.report.__file__).parents[1] / "params.yaml").read_text())
    monkeypatch.setenv("DVC_ROOT", str(tmp_path))
    with pytest.raises(SystemExit) as exit_info:
        stages.report.run_main(main, ["--params", str(params), "--set", "demos.skills=[open_drawer]"])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2
    assert err == "error: data/metrics/eval/open_drawer/seed0.json: no evaluation of open_drawer with seed 0 " \
                  "(run stage evaluate@open_drawer-0)"


def test_online_baseline_steps_to_match_are_shown_per_seed(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)
    _eval(tmp_path, "a", 1, base=10, tuned=20)
    online = tmp_path / "data/metrics/finetune/a/online-seed0.json"
    online.parent.mkdir(parents=True, exist_ok=True)
    online.write_text(json.dumps({"steps_to_match": 2880, "env_steps": 14400,
                                  "evaluation": {"successes": 9, "episodes": 10, "success_rate": 0.9}}))
    row = skill_row(tmp_path, "a", [0, 1])
    assert row["online_steps_to_match"] == [2880, None] and row["online_env_steps"] == [14400, None]
    assert row["online_success_rate"] == 0.9 and row["online_evaluated_seeds"] == 1  # seed 1 was not run online
    summary = summarise({"a": row})
    assert summary["mean_online_success_rate"] == 0.9
    table = markdown(summary)
    assert "| 90% · 2,880, not reached (of 14,400, —) |" in table
    assert next(line for line in table.splitlines() if line.startswith("| **mean**")).endswith("| | | 90% |")


def test_mode_coverage_pools_the_seeds_counts_beside_the_demos(tmp_path: Path) -> None:
    from diwa.evaluation.modes import mode_coverage

    # strategies not in alphabetical order: the metrics JSON sorts keys, the table keeps the rule's order
    for seed, base, tuned in ((0, ["push", "push", "between"], ["grasp"]), (1, ["grasp"], ["grasp", "push"])):
        path = _eval(tmp_path, "a", seed, base=10, tuned=20)
        evaluation = json.loads(path.read_text())
        for name, modes in (("base", base), ("finetuned", tuned)):
            evaluation[name]["modes"] = mode_coverage(("push", "grasp"), modes, ["push", "grasp", "grasp", "grasp"],
                                                      0.95)
        path.write_text(json.dumps(evaluation, sort_keys=True))
    _eval(tmp_path, "b", 0, base=10, tuned=20)  # no modes recognised (another env): no row in the modes table
    _eval(tmp_path, "b", 1, base=10, tuned=20)
    rows = {s: skill_row(tmp_path, s, [0, 1]) for s in ("a", "b")}
    modes = rows["a"]["modes"]
    assert modes["demo_share"] == {"push": 0.25, "grasp": 0.75} and modes["accuracy"] == 0.95
    assert modes["base"] == {"share": {"push": 0.5, "grasp": 0.25}, "between": 0.25, "rollouts": 4}  # 2+1 of 4
    assert modes["finetuned"] == {"share": {"push": 1 / 3, "grasp": 2 / 3}, "between": 0.0, "rollouts": 3}
    assert "modes" not in rows["b"]
    table = markdown(summarise(rows))
    assert "| a | push / grasp | 25% / 75% | 50% / 25%, 25% between (of 4) | 33% / 67%, 0% between (of 3) | 95% |" \
        in table.splitlines()
    assert not any(line.startswith("| b | push") for line in table.splitlines())

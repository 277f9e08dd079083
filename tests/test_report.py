"""The report pools every seed's evaluation per skill and gives the spread over seeds."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from stages.report import markdown, skill_row, summarise


def _eval(root: Path, skill: str, seed: int, base: int, tuned: int, n: int = 50) -> None:
    path = root / f"data/metrics/eval/{skill}/seed{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    row = lambda k: {"success_rate": k / n, "successes": k, "episodes": n, "ci_low": 0.0, "ci_high": 1.0,  # noqa: E731
                     "imagination": {"imagined_success_rate": 0.9},
                     "replay": {"given_real_success": 0.5 + seed / 10, "given_real_failure": 0.7},
                     "filtered": {"given_real_success": 0.9, "given_real_failure": 0.2}}
    sensitivity = [{"noise": 0.3, "real_drop": 0.4, "imagined_drop": 0.02 * (seed + 1)}]
    branching = {"points": 40 + seed, "real_flips": 4, "imagined_flip_given_real_flip": 0.25 * (seed + 1),
                 "imagined_flip_given_no_real_flip": 0.1,
                 "by_key": {"scene": {"real": 0.02, "imagined": 0.01, "correlation": 0.1 + 0.2 * seed}}}
    path.write_text(json.dumps({"base": row(base), "finetuned": row(tuned), "sensitivity": sensitivity,
                                "branching": branching}))


def test_two_seeds_are_pooled_per_skill_with_their_spread(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)  # +20 points
    _eval(tmp_path, "a", 1, base=20, tuned=20)  # +0
    _eval(tmp_path, "b", 0, base=25, tuned=30)
    _eval(tmp_path, "b", 1, base=25, tuned=40)
    rows = {s: skill_row(tmp_path, s, [0, 1]) for s in ("a", "b")}
    a = rows["a"]
    assert a["base"]["successes"] == 30 and a["base"]["episodes"] == 100 and a["base"]["success_rate"] == 0.3
    assert a["difference"]["value"] == pytest.approx(0.1)
    assert a["difference"]["ci_low"] < 0.1 < a["difference"]["ci_high"]
    assert a["difference"]["seed_sd"] == pytest.approx(0.2 / 2 ** 0.5)  # sd of (+0.2, 0.0)
    assert a["by_seed"]["1"] == {"base": 0.4, "finetuned": 0.4, "difference": 0.0}
    assert a["imagined_at_eval"] == {"base": 0.9, "finetuned": 0.9}
    assert a["replay"] == pytest.approx({"given_real_success": 0.55, "given_real_failure": 0.7})  # mean over seeds
    assert a["filtered"] == pytest.approx({"given_real_success": 0.9, "given_real_failure": 0.2})
    summary = summarise(rows)
    assert summary["mean_difference_by_seed"] == pytest.approx({"0": 0.15, "1": 0.15})
    assert summary["mean_difference_seed_sd"] == pytest.approx(0.0)
    table = markdown(summary)
    assert "Seeds [0, 1]" in table and "sd over seeds 14" in table and "90% → 90%" in table and "| 55% / 70% · 90% / 20% |" in table
    assert a["sensitivity"] == [pytest.approx({"noise": 0.3, "real_drop": 0.4, "imagined_drop": 0.03})]
    assert table.count("σ 0.3: 40 / 3 pts") == 3  # skills a and b, and their mean
    assert a["branching"]["points"] == 81 and a["branching"]["real_flips"] == 8  # counts summed over seeds
    assert a["branching"]["by_key"]["scene"]["correlation"] == pytest.approx(0.2)  # rates averaged
    assert "| a | 81 | 0.020 / 0.010 (+0.20) | 8 | 38% / 10% |" in table
    assert "| **mean** | 162 | (+0.20) | 16 | 38% / 10% |" in table


def test_a_missing_seed_is_a_clear_error(tmp_path: Path) -> None:
    _eval(tmp_path, "a", 0, base=10, tuned=20)
    with pytest.raises(FileNotFoundError, match="a/seed1.json: no evaluation of a with seed 1"):
        skill_row(tmp_path, "a", [0, 1])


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
    assert next(line for line in table.splitlines() if line.startswith("| **mean**")).endswith("| | 90% |")

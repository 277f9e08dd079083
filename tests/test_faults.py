"""scripts/faults.py on a few of its cheapest cases: those that need no finished DAG (bad params, bad flags, a
text file as the MLflow store, a writer that raises), each in its own copy of the repository."""
from __future__ import annotations

import functools
import importlib.util
import sys
from pathlib import Path

import pytest

from conftest import REPO

CHEAP = ["params/out-of-range agent option", "params/misspelt section dynamcs -> train_dynamics", "params/--seed -1",
         "params/garbage YAML", "experts/--skills fly", "compare/sqlite:/// URI of a text file", "atomic/writer raises"]


@functools.cache
def _faults():
    """scripts/faults.py, loaded once (the background phase and test_refusal_verdicts share it)."""
    spec = importlib.util.spec_from_file_location("faults", REPO / "scripts" / "faults.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["faults"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def _cheap_cases(tmp_path: Path, phase: object) -> list:
    """The cases' subprocesses, in the background while the other tests run."""
    faults = _faults()
    base = tmp_path / "base"
    base.mkdir()
    faults.copy_repo(base)
    faults.tiny_params(base)
    cases = [c for c in faults.all_cases() if c.name in CHEAP]
    assert sorted(c.name for c in cases) == sorted(CHEAP)
    return [r for case in cases for r in faults.run_case(case, base, tmp_path / "cases")]


@pytest.mark.slow
@pytest.mark.background.with_args(_cheap_cases)
def test_cheap_fault_cases_are_clean(background: object) -> None:
    results = background.result()
    bad = [f"{r.name}: {r.verdict} ({r.got})\n{r.tail}" for r in results if r.verdict != "clean"]
    assert not bad, "\n".join(bad)
    assert all(r.got.startswith("rc 2: error: ") for r in results if r.name != "atomic/writer raises")


def test_refusal_verdicts(tmp_path: Path) -> None:
    """The classification itself: a traceback, exit 0, a changed artifact, two error lines."""
    faults = _faults()
    (tmp_path / "data").mkdir()
    ctx = faults.Ctx("case", "error line", tmp_path, {})
    before = faults.snapshot(tmp_path)

    def proc(rc: int, stderr: str) -> object:
        return faults.Proc(["x"], rc, "", stderr, 0.1)

    assert faults.judge_refusal(ctx, proc(2, "error: bad\n"), before).verdict == "clean"
    assert faults.judge_refusal(ctx, proc(1, "Traceback (most recent call last):\nValueError\n"), before).verdict \
        == "traceback"
    assert faults.judge_refusal(ctx, proc(0, ""), before).verdict == "silent"
    assert faults.judge_refusal(ctx, proc(2, "error: a\nerror: b\n"), before).verdict == "no-error-line"
    assert faults.judge_refusal(ctx, proc(2, "error: bad\nmore\n"), before).verdict == "no-error-line"
    (tmp_path / "data" / "out.pt").write_bytes(b"half")
    assert faults.judge_refusal(ctx, proc(2, "error: bad\n"), before).verdict == "lost"

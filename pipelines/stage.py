"""Run one DVC stage as `dvc repro --single-item`, streaming its output line by line."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from pipelines.prefork import USAGE_ENV, forked_usage

# DVC's own words for what it did with a stage (dvc/stage/__init__.py, run.py, cache.py).
_RAN = re.compile(r"^Running stage '(?P<name>[^']+)'")
_SKIPPED = re.compile(r"^Stage '(?P<name>[^']+)' didn't change, skipping")
_RESTORED = re.compile(r"^Stage '(?P<name>[^']+)' is cached - skipping run, checking out outputs")
TAIL_LINES = 15


class Outcome(StrEnum):
    """What DVC did with a stage."""

    RAN = "ran"            # the command ran (DVC found a changed dep, param or out)
    SKIPPED = "skipped"    # up to date: DVC printed "didn't change, skipping"
    RESTORED = "restored"  # found in DVC's run cache: outputs checked out, command not run
    FAILED = "failed"
    NOT_RUN = "not run"    # an upstream stage failed


@dataclass(frozen=True)
class StageResult:
    """What DVC did with a stage, and what its `dvc repro` process (with the stage's command) cost."""

    outcome: Outcome
    wall_s: float        # the whole `dvc repro --single-item` process: DVC's checks, the command, caching
    cpu_s: float         # user + system CPU time of that process, everything it waited for and its stage server fork
    max_rss_mb: float    # the largest resident set among them

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able copy (the outcome as its string)."""
        return {**asdict(self), "outcome": self.outcome.value}


class StageFailed(RuntimeError):
    """`dvc repro` of a stage exited non-zero; the message ends with the last lines it printed."""


def dvc_command(name: str) -> list[str]:
    """The command that reproduces one stage: DVC checks it is out of date and commits it to dvc.lock."""
    # --wait-for-lock: parallel `dvc repro` processes queue for the repo lock instead of failing after 3 s.
    return [sys.executable, "-m", "dvc", "--wait-for-lock", "repro", "--single-item", name]


def stage_env(extra: Mapping[str, str]) -> dict[str, str]:
    """This process's environment with this Python first on PATH, unbuffered output and `extra` added."""
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.setdefault("DVC_NO_ANALYTICS", "1")
    env["PYTHONUNBUFFERED"] = "1"  # stage output reaches the log as it is printed
    env.update(extra)
    return env


def outcome_of(lines: list[str], name: str) -> Outcome:
    """Read DVC's output for what it did with the stage (`ran` unless DVC said it skipped or restored)."""
    for line in lines:
        for pattern, outcome in ((_SKIPPED, Outcome.SKIPPED), (_RESTORED, Outcome.RESTORED), (_RAN, Outcome.RAN)):
            m = pattern.match(line.strip())
            if m and m.group("name") == name:
                return outcome
    return Outcome.RAN


def _wait(proc: subprocess.Popen[str]) -> tuple[int, float, float]:
    """Reap `proc`: (exit code, CPU seconds of it and its waited-for descendants, their peak RSS in MB)."""
    if not hasattr(os, "wait4"):  # not POSIX: no resource usage
        return proc.wait(), float("nan"), float("nan")
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    rss_mb = usage.ru_maxrss / (1024 * 1024 if sys.platform == "darwin" else 1024)  # bytes on macOS, KiB on Linux
    return proc.returncode, usage.ru_utime + usage.ru_stime, rss_mb


def run_stage_process(name: str, root: Path, extra_env: Mapping[str, str],
                      log: Callable[[str], None]) -> StageResult:
    """Run `dvc repro --single-item name` in `root`, passing each output line to `log`; raise StageFailed."""
    started = time.perf_counter()
    usage = tempfile.NamedTemporaryFile(prefix="diwa-usage-", suffix=".jsonl", delete=False)  # a stage server's
    usage.close()
    env = stage_env({**extra_env, USAGE_ENV: usage.name})
    proc = subprocess.Popen(dvc_command(name), cwd=root, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, bufsize=1,
                            errors="replace")
    status_lines: list[str] = []  # DVC's lines about the stage (a stage can print a lot)
    tail: deque[str] = deque(maxlen=TAIL_LINES)
    assert proc.stdout is not None
    try:
        for raw in proc.stdout:
            line = raw.rstrip("\n").split("\r")[-1]  # keep the last state of a redrawn progress line
            if not line.strip():
                continue
            log(line)
            tail.append(line)
            if line.startswith(("Running stage", "Stage '")):
                status_lines.append(line)
    except BaseException:  # cancelled or interrupted: do not leave the stage running
        proc.terminate()
        proc.wait(timeout=30)
        Path(usage.name).unlink(missing_ok=True)
        raise
    rc, cpu_s, rss_mb = _wait(proc)
    forked_cpu_s, forked_rss_mb = forked_usage(Path(usage.name))
    cpu_s, rss_mb = cpu_s + forked_cpu_s, max(rss_mb, forked_rss_mb)
    if rc != 0:
        said = [line for line in tail if not line.startswith(("Running stage", "> "))]  # drop DVC's echo
        raise StageFailed(f"stage {name!r} failed (dvc exit code {rc}):\n" + "\n".join(said))
    return StageResult(outcome_of(status_lines, name), time.perf_counter() - started, cpu_s, rss_mb)

"""Shared test setup: choose MuJoCo's headless backend before anything imports mujoco."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from diwa.envs.rendering import select_backend

REPO = Path(__file__).resolve().parents[1]
select_backend("auto")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread for the test (bit-reproducible training), the previous count restored after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def run_env(tmp_path: Path) -> dict[str, str]:
    """Environment for subprocesses: repo importable, MLflow in a temporary SQLite file."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")])
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def copy_repo(dest: Path) -> None:
    """Copy the repository's tracked and unignored files into `dest` (a fresh checkout for e2e tests)."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        if (REPO / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, dest / name)

"""The stage server: `python -m stages.X` runs in a fork of it, with its own argv, folder, environment and streams."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from conftest import TINY, subprocess_env

from pipelines.prefork import SERVER_ENV, USAGE_ENV, forked_usage, stage_server

ROOT = Path(__file__).resolve().parents[1]
ECHO = '''
import json, os, signal, sys, time
import stages
if "--sleep" in sys.argv:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(7))
    open("worker.pid", "w").write(str(os.getpid()))
    time.sleep(60)
print(json.dumps({"argv": sys.argv[1:], "cwd": os.getcwd(), "pid": os.getpid(), "foo": os.environ.get("FOO"),
                  "server": os.environ.get("DIWA_STAGE_SERVER"), "name": __name__}))
print("to stderr", file=sys.stderr)
sys.exit(int(os.environ.get("CODE", "0")))
'''


def _repo(tmp_path: Path) -> Path:
    """A repository with diwa's stages package hook, the server module and one small stage."""
    for rel in ("stages/__init__.py", "pipelines/__init__.py", "pipelines/prefork.py", "pipelines/stage.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    (tmp_path / "stages" / "echo.py").write_text(ECHO)
    return tmp_path


def _start(repo: Path, env: dict[str, str], *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "stages.echo", *args], cwd=repo, env={**os.environ, **env},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_stage_runs_in_a_fork_with_its_own_argv_folder_environment_streams_and_exit_code(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    with stage_server(repo, {"FOO": "server"}, preload=("json",)) as env:
        assert SERVER_ENV in env
        usage = tmp_path / "usage.jsonl"
        proc = _start(repo, {**env, "FOO": "client", "CODE": "3", USAGE_ENV: str(usage)}, "--skill", "x y")
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3
    seen = json.loads(out)
    assert seen == {"argv": ["--skill", "x y"], "cwd": str(repo), "pid": seen["pid"], "foo": "client",
                    "server": None, "name": "__main__"}
    assert seen["pid"] != proc.pid  # it ran in the server's fork, not in the client
    assert "to stderr" in err
    cpu_s, rss_mb = forked_usage(usage)
    assert cpu_s > 0 and rss_mb > 10 and not usage.exists()


def test_without_a_server_the_stage_runs_in_its_own_process(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    proc = _start(repo, {SERVER_ENV: str(tmp_path / "gone.sock")})
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and json.loads(out)["pid"] == proc.pid


def test_a_repository_without_the_stages_hook_gets_no_server(tmp_path: Path) -> None:
    with stage_server(tmp_path, {"A": "1"}) as env:
        assert env == {"A": "1"}


def _pid_when_running(repo: Path) -> int:
    for _ in range(600):
        if (repo / "worker.pid").exists() and (repo / "worker.pid").read_text():
            return int((repo / "worker.pid").read_text())
        time.sleep(0.05)
    raise AssertionError("the stage never started")


def _gone(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_sigterm_to_the_client_reaches_the_stage_and_its_exit_code_comes_back(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    with stage_server(repo, {}, preload=("json",)) as env:
        proc = _start(repo, env, "--sleep")
        _pid_when_running(repo)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 7


def test_the_stage_ends_when_its_client_is_killed(tmp_path: Path) -> None:
    repo = _repo(tmp_path)
    with stage_server(repo, {}, preload=("json",)) as env:
        proc = _start(repo, env, "--sleep")
        worker = _pid_when_running(repo)
        proc.kill()
        proc.wait(timeout=30)
        assert _gone(worker, 30)


def _tensors(obj: object, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor in a nested checkpoint, by its path of keys."""
    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else []
    return {k: v for key, value in items for k, v in _tensors(value, f"{prefix}/{key}").items()}


@pytest.mark.slow
def test_real_stages_give_the_same_outputs_through_the_server(tmp_path: Path) -> None:
    """collect_play and train_dynamics at the tiny scale, as plain processes and through the server: same outputs."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for section in ("play", "dynamics"):
        params[section].update(TINY[section])
    results = []
    for mode in ("plain", "served"):
        root = tmp_path / mode
        root.mkdir()
        (root / "params.yaml").write_text(yaml.safe_dump(params))
        env = dict(subprocess_env(tmp_path), DVC_ROOT=str(root))
        with stage_server(ROOT, env) if mode == "served" else contextlib.nullcontext(env) as run_env:
            assert (SERVER_ENV in run_env) == (mode == "served")
            for stage in ("collect_play", "train_dynamics"):
                done = subprocess.run([sys.executable, "-m", f"stages.{stage}"], cwd=ROOT, env=run_env,
                                      capture_output=True, text=True, timeout=600)
                assert done.returncode == 0, done.stderr[-2000:]
        weights = _tensors(torch.load(root / "data" / "dynamics.pt", weights_only=False))
        results.append(((root / "data" / "play.hdf5").read_bytes(), weights))
    (play, plain), (served_play, served) = results
    assert play == served_play
    assert plain and plain.keys() == served.keys() and all(torch.equal(plain[k], served[k]) for k in plain)


def test_the_server_does_not_import_mujoco_whose_gl_platform_a_stage_picks_first() -> None:
    """MuJoCo loads its OpenGL platform at import, from MUJOCO_GL: a fork must import it after the stage sets that."""
    probe = ("import importlib, sys; from pipelines.prefork import PRELOAD; "
             "[importlib.import_module(m) for m in PRELOAD]; print('mujoco' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "False", done.stderr

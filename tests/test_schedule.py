"""`python -m pipelines.schedule`: cron + new-data deployments served against a real Prefect server on loopback."""
from __future__ import annotations

import contextlib
import datetime
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dvc.repo import Repo  # DVC sets up its log handler on import: on the real stderr, not on a test's capsys one

from conftest import REPO, Phase

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipelines.schedule import SERVER_PID, ScheduleError, check_cron, healthy, main, prefect_api  # noqa: E402

HELLO_DAG = '''\
stages:
  hello:
    cmd: python -c "open('hello.txt', 'w').write('hi')"
    outs:
      - hello.txt
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1)
        return s.connect_ex(("127.0.0.1", port)) == 0


def hello_repo(path: Path) -> Path:
    """A git + DVC repository with this checkout's pipelines/ and a one-stage dvc.yaml."""
    path.mkdir()
    subprocess.run(["git", "init", "-q"], cwd=path, check=True)
    Repo.init(str(path)).close()
    shutil.copytree(REPO / "pipelines", path / "pipelines", ignore=shutil.ignore_patterns("__pycache__"))
    (path / "dvc.yaml").write_text(HELLO_DAG)
    return path


def test_bad_cron_and_unreachable_api_are_one_line_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert check_cron("*/15 2-4 * * 1-5") == "*/15 2-4 * * 1-5"
    with pytest.raises(ScheduleError, match="--cron '0 3 \\* \\*': .*expected five fields"):
        check_cron("0 3 * *")
    with pytest.raises(ScheduleError, match="--timezone 'Mars/Base'"):
        check_cron("0 3 * * *", "Mars/Base")
    monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{_free_port()}/api")
    with pytest.raises(ScheduleError, match="no healthy Prefect API there"), prefect_api(tmp_path):
        pass
    monkeypatch.delenv("PREFECT_API_URL")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(ScheduleError, match="is in use: choose --port"), \
                prefect_api(tmp_path, port=busy.getsockname()[1]):
            pass


def test_schedule_command_checks_its_flags_before_starting_anything(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    repo = hello_repo(tmp_path / "r")
    capsys.readouterr()  # dvc init's messages
    for args, message in ((["--cron", "daily"], "error: --cron 'daily'"),
                          (["--stages", "nope"], "error: unknown stage 'nope' (stages: hello)"),
                          (["--retries", "-1"], "error: --retries: must not be negative"),
                          (["--poll-interval", "-5"], "error: --poll-interval: must be >= 0")):
        assert main(["--repo", str(repo), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and len(err.strip().splitlines()) == 1, err
    assert main(["--repo", str(tmp_path)]) == 2
    assert "not inside a DVC repository" in capsys.readouterr().err


def test_python_m_pipelines_schedule_runs_in_a_checkout_without_pythonpath(tmp_path: Path) -> None:
    repo = hello_repo(tmp_path / "r")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-m", "pipelines.schedule", "--cron", "0 3 * *"], cwd=repo, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("error: --cron '0 3 * *': ") and len(done.stderr.strip().splitlines()) == 1


def _serve(tmp_path: Path, phase: Phase) -> dict:
    """`python -m pipelines.schedule` until both deployments are registered, then SIGTERM, in the background while
    the other tests run: its output, exit code, deployments and whether its server outlived it."""
    from prefect.client.orchestration import SyncPrefectClient

    repo = hello_repo(tmp_path / "repo")
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    # as a user runs it: no PYTHONPATH, `pipelines` is the checkout's, found from the working directory
    env = {k: v for k, v in phase.environ.items() if k not in ("PREFECT_API_URL", "PYTHONPATH")}
    env.update(PREFECT_HOME=str(tmp_path / "prefect-home"), MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path / 'm.db'}",
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    cmd = [sys.executable, "-m", "pipelines.schedule", "--repo", str(repo), "--port", str(port),
           "--cron", "30 4 * * 1-5", "--timezone", "Europe/Berlin", "--poll-interval", "3600",
           "--server-timeout", "150"]
    started = time.perf_counter()
    proc = phase.popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deployments: dict = {}
    try:
        deadline = time.monotonic() + 240
        while len(deployments) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, f"pipelines.schedule exited {proc.returncode}:\n{proc.stdout.read()}"
            if healthy(url):
                with SyncPrefectClient(api=url) as client:
                    deployments = {d.name: d for d in client.read_deployments()}
            time.sleep(1)
        ready = time.perf_counter() - started
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)  # what a supervisor's stop does
        try:
            out, _ = proc.communicate(timeout=90)
        finally:
            pid_file = repo / SERVER_PID
            left = pid_file.exists()
            if left:  # the server outlived pipelines.schedule: clean up, the test's assertions fail
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.killpg(int(pid_file.read_text()), signal.SIGKILL)
    return {"repo": repo, "url": url, "out": out, "returncode": proc.returncode, "deployments": deployments,
            "ready": ready, "port_open": _port_open(port), "pid_file_left": left}


@pytest.mark.slow
@pytest.mark.background.with_args(_serve)
def test_schedule_serves_cron_and_new_data_deployments_on_a_local_prefect_server(background: Phase) -> None:
    done = background.result()
    repo, url, out, deployments = done["repo"], done["url"], done["out"], done["deployments"]
    print(f"\npython -m pipelines.schedule: server started and deployments registered in {done['ready']:.1f} s")
    assert set(deployments) == {"scheduled", "new-data"}, out
    cron, poll = deployments["scheduled"], deployments["new-data"]
    assert [(s.schedule.cron, s.schedule.timezone, s.active) for s in cron.schedules] == \
        [("30 4 * * 1-5", "Europe/Berlin", True)]
    assert [s.schedule.interval for s in poll.schedules] == [datetime.timedelta(hours=1)]
    assert cron.parameters["repo"] == str(repo) and "only_if_new_data" not in cron.parameters
    assert poll.parameters["only_if_new_data"] is True
    assert f"serving diwa-pipeline on {url}: cron '30 4 * * 1-5', new-data check every 3600 s" in out
    assert done["returncode"] == 0, out
    assert not done["port_open"] and not done["pid_file_left"], "the Prefect server was left running"

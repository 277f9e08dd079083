"""Shared test setup: choose MuJoCo's headless backend before anything imports mujoco; the subprocess environment;
end-to-end phases that run in the background while the other tests run."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml

from diwa.envs.rendering import select_backend

REPO = Path(__file__).resolve().parents[1]
TINY = yaml.safe_load((REPO / "tests" / "tiny_params.yaml").read_text())  # section -> its tiny values (end-to-end tests)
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


def subprocess_env(tmp: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for subprocesses: repo importable, MLflow in a SQLite file under `tmp`, and one torch thread
    per stage (DIWA_TORCH_THREADS=1, as `make repro` runs them): at the tiny scale a second thread buys nothing,
    and on a busy machine two spinning threads per process made the stages many times slower. `base`: the
    environment to start from (default os.environ; a background phase passes phase.environ)."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")])
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp / 'mlflow.db'}"
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["DIWA_TORCH_THREADS"] = "1"
    return env


@pytest.fixture
def run_env(tmp_path: Path) -> dict[str, str]:
    """subprocess_env in the test's tmp_path."""
    return subprocess_env(tmp_path)


def copy_repo(dest: Path) -> None:
    """Copy the repository's tracked and unignored files into `dest` (a fresh checkout for e2e tests)."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        if (REPO / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, dest / name)


# ---------------------------------------------------------------- background phases of end-to-end tests


class Phase:
    """The subprocess part of an end-to-end test, `fn(work, phase)`, run on a thread of its own.

    A test marked `@pytest.mark.background.with_args(fn)` gets its phase from the `background` fixture. When such a
    test is selected, its phase starts as the session's first test starts, so that its chain of processes (mostly
    one core, most of it process start-up) runs beside the other tests instead of in turn; the test itself runs
    last (pytest_collection_modifyitems), waits for the phase and makes its assertions as before. An assertion that
    fails inside the phase fails the test. Phases with the same `lane=` (default "side") run one after another, in
    the order of the tests. The processes a phase starts (`popen`, `run`) get a process group of their own; those
    still running when the session ends (the test deselected by -x, an interrupt) are killed. A phase builds its
    processes' environment from `phase.environ`, the one the session started with, never from os.environ, which
    the tests running meanwhile monkeypatch; nor does it use relative paths (a test may chdir)."""

    def __init__(self, fn: Callable[[Path, Phase], Any], work: Path, environ: Mapping[str, str]) -> None:
        self.fn, self.work, self.environ = fn, work, dict(environ)
        self.procs: list[subprocess.Popen[str]] = []
        self.stopped = threading.Event()
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None
        self.seconds = 0.0

    def __call__(self) -> None:
        start = time.perf_counter()
        try:
            if self.stopped.is_set():
                raise RuntimeError("the session ended before this phase started")
            self.value = self.fn(self.work, self)
        except BaseException as err:  # re-raised in the test by result()
            self.error = err
        self.seconds = time.perf_counter() - start
        self.done.set()

    def popen(self, cmd: list[str], **kwargs: Any) -> subprocess.Popen[str]:
        if self.stopped.is_set():
            raise RuntimeError("the session ended before this phase finished")
        proc = subprocess.Popen(cmd, start_new_session=True, text=True, **kwargs)
        self.procs.append(proc)
        return proc

    def run(self, cmd: list[str], cwd: Path, env: dict[str, str],
            timeout: float = 600) -> subprocess.CompletedProcess[str]:
        """`cmd` to its end, output captured; a non-zero exit status fails the test with the output."""
        proc = self.popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._kill(proc)
            raise
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{out}\n{err}"
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)

    @staticmethod
    def _kill(proc: subprocess.Popen[str]) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()

    def result(self) -> Any:
        self.done.wait()
        if self.error is not None:
            raise self.error
        return self.value

    def stop(self) -> None:
        self.stopped.set()
        for proc in self.procs:
            self._kill(proc)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests with a background phase run last (in their order): the others run while the phases do, and only
    then does the session wait for the phases. Not under pytest-xdist (see _background_phases)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        items.sort(key=lambda item: item.get_closest_marker("background") is not None)  # a stable sort


def _run_lane(phases: list[Phase]) -> None:
    for phase in phases:
        phase()


@pytest.fixture(scope="session", autouse=True)
def _background_phases(request: pytest.FixtureRequest,
                       tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Phase]]:
    """Start the phases of the selected tests marked background, a thread per lane (not under pytest-xdist,
    whose workers each collect every test: there each test runs its phase itself)."""
    phases: dict[str, Phase] = {}
    lanes: dict[str, list[Phase]] = {}
    environ = dict(os.environ)  # before any test monkeypatches it
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        for item in request.session.items:
            mark = item.get_closest_marker("background")
            if mark is not None:
                fn = mark.args[0]
                phases[item.nodeid] = Phase(fn, tmp_path_factory.mktemp(fn.__name__.strip("_")), environ)
                lanes.setdefault(mark.kwargs.get("lane", "side"), []).append(phases[item.nodeid])
    threads = [threading.Thread(target=_run_lane, args=(lane,), name=f"lane-{name}", daemon=True)
               for name, lane in lanes.items()]
    for thread in threads:
        thread.start()
    yield phases
    for phase in phases.values():
        phase.stop()
    for thread in threads:
        thread.join(timeout=60)


@pytest.fixture
def background(request: pytest.FixtureRequest, _background_phases: dict[str, Phase], tmp_path: Path) -> Phase:
    """The test's background phase (run here and now if the session did not start it); the test's
    phase.result() waits for it, its value or its failure."""
    phase = _background_phases.get(request.node.nodeid)
    if phase is None:
        phase = Phase(request.node.get_closest_marker("background").args[0], tmp_path, os.environ)
        request.addfinalizer(phase.stop)
        phase()
    return phase

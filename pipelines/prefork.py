"""A stage server: one process that has imported torch, MLflow and diwa forks a child for each stage command.

Every `python -m stages.X` that the flow's `dvc repro` starts spends ~5 s importing torch, torch._dynamo
(on the first optimizer step), MLflow and its SQL store before its first line of work: 71 stages, two at
a time, lose minutes to it. While the flow runs, `python -m stages.X` hands its module name, arguments,
working directory, environment and standard streams to this server instead (`hand_off`, called from
`stages/__init__.py` when DIWA_STAGE_SERVER is set). The server forks; the fork runs the module as
`__main__` exactly as the interpreter would, and the client exits with its exit code. DVC still runs the
command, hashes its outputs and writes the lock; a stage run without the server (plain `dvc repro`, a
user's shell) is unchanged.

Processes: the server (single-threaded, so forking it is safe) forks a *waiter* per request, and the
waiter forks the *worker* that runs the stage in its own process group. The waiter sends the worker's
exit status and resource usage to the client, passes on SIGTERM, SIGINT and SIGHUP from the client, and
kills the worker's group if the client goes away (killed by `dvc` or the flow).

The standard library has no server of this kind for command lines (multiprocessing's forkserver serves
its own Process objects only), hence this module.
"""
from __future__ import annotations

import atexit
import contextlib
import importlib
import json
import os
import runpy
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

SERVER_ENV = "DIWA_STAGE_SERVER"  # the server's socket: set for the stage processes while the flow runs
USAGE_ENV = "DIWA_STAGE_USAGE"  # a file: the client appends its worker's CPU seconds and peak memory
# What the stages import before their first line of work (the costly parts: torch._dynamo on the first
# optimizer step, MLflow and its SQL store); the stage modules themselves are run fresh in each fork.
# Not MuJoCo: it loads its OpenGL platform at import, from MUJOCO_GL, which a stage sets first.
PRELOAD = ("numpy", "torch", "torch._dynamo", "h5py", "matplotlib.pyplot", "mlflow",
           "mlflow.store.tracking.sqlalchemy_store", "diwa.config", "diwa.tracking", "diwa.envs", "diwa.policy",
           "diwa.rl", "diwa.reward", "diwa.world_model", "diwa.imagination", "diwa.evaluation", "stages.common")
FORWARDED = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
KILL_GRACE_S = 20.0  # after the client is gone: SIGTERM to the worker's group, then SIGKILL this much later
START_TIMEOUT_S = 120.0
_HEADER = struct.Struct("!I")  # the length of the JSON request that follows
_SIGNAL = struct.Struct("!i")  # a signal number the client forwards


def hand_off(address: str, module: str, args: Sequence[str]) -> None:
    """Run `python -m module args` in a fork of the stage server and exit with its code; return if unreachable."""
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        client.connect(address)
    except OSError:  # no server (the flow ended, or another machine): run the stage in this process
        client.close()
        return
    request = json.dumps({"module": module, "args": list(args), "cwd": os.getcwd(), "env": dict(os.environ)})
    payload = request.encode()
    socket.send_fds(client, [_HEADER.pack(len(payload)) + payload], [0, 1, 2])

    def forward(signum: int, _frame: Any) -> None:
        with contextlib.suppress(OSError):
            client.sendall(_SIGNAL.pack(signum))

    for sig in FORWARDED:
        signal.signal(sig, forward)
    reply = b""
    while not reply.endswith(b"\n"):
        chunk = client.recv(4096)
        if not chunk:
            break
        reply += chunk
    if not reply.endswith(b"\n"):
        print(f"error: the stage server at {address} went away while running {module}", file=sys.stderr)
        sys.exit(1)
    result = json.loads(reply)
    usage_file = os.environ.get(USAGE_ENV)
    if usage_file:
        with open(usage_file, "a") as fh:
            fh.write(json.dumps({"cpu_s": result["cpu_s"], "max_rss_mb": result["max_rss_mb"]}) + "\n")
    sys.exit(result["exit"])


def forked_usage(path: Path) -> tuple[float, float]:
    """CPU seconds and peak MB that `hand_off` appended to the USAGE_ENV file `path` (read, then deleted)."""
    cpu_s, rss_mb = 0.0, 0.0
    with contextlib.suppress(OSError):
        for line in path.read_text().splitlines():
            record = json.loads(line)
            cpu_s, rss_mb = cpu_s + record["cpu_s"], max(rss_mb, record["max_rss_mb"])
        path.unlink()
    return cpu_s, rss_mb


def _exit_code(status: int) -> int:
    """A shell's exit code for a wait status: the code, or 128 + the signal that killed it."""
    return os.waitstatus_to_exitcode(status) if os.WIFEXITED(status) else 128 + os.WTERMSIG(status)


def _run_module(module: str) -> int:
    """Run `module` as __main__ (as `python -m` does); its exit code."""
    code = 0
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as stop:
        if stop.code is None or isinstance(stop.code, int):
            code = stop.code or 0
        else:
            print(stop.code, file=sys.stderr)
            code = 1
    except BaseException:  # noqa: BLE001 - the interpreter would print it and exit 1
        traceback.print_exc()
        code = 1
    atexit._run_exitfuncs()  # what the interpreter does at exit (MLflow flushes, temporary files)
    sys.stdout.flush()
    sys.stderr.flush()
    return code


def _worker(request: Mapping[str, Any], fds: Sequence[int]) -> None:
    """In the fork: take the client's streams, folder, environment and argv; run the stage; never return."""
    code = 1
    try:
        os.setsid()  # its own process group: the waiter can stop it with everything it started
        for target, fd in zip((0, 1, 2), fds):
            os.dup2(fd, target)
            os.close(fd)
        for sig in FORWARDED + (signal.SIGCHLD,):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update({k: v for k, v in request["env"].items() if k != SERVER_ENV})
        sys.argv = [request["module"], *request["args"]]
        code = _run_module(request["module"])
    finally:
        os._exit(code)


def _kill_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def _serve_one(conn: socket.socket) -> None:
    """In the waiter: fork the worker, relay signals from the client, then send it the exit status."""
    header, fds, _, _ = socket.recv_fds(conn, _HEADER.size, 3)
    (size,) = _HEADER.unpack(header)
    payload = b""
    while len(payload) < size:
        chunk = conn.recv(size - len(payload))
        if not chunk:
            return
        payload += chunk
    request = json.loads(payload)
    pid = os.fork()
    if pid == 0:
        conn.close()
        _worker(request, fds)
    for fd in fds:
        os.close(fd)
    pidfd = os.pidfd_open(pid)
    poller = select.poll()
    poller.register(conn, select.POLLIN)
    poller.register(pidfd, select.POLLIN)
    deadline: float | None = None  # set once the client is gone
    while True:
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic()) * 1000
        events = dict(poller.poll(timeout))
        if pidfd in events:
            break
        if deadline is not None and time.monotonic() >= deadline:
            _kill_group(pid, signal.SIGKILL)
            deadline = time.monotonic() + 3600
        if conn.fileno() in events:
            data = conn.recv(_SIGNAL.size)
            if len(data) == _SIGNAL.size:
                _kill_group(pid, _SIGNAL.unpack(data)[0])
            else:  # the client is gone: stop the stage
                poller.unregister(conn)
                _kill_group(pid, signal.SIGTERM)
                deadline = time.monotonic() + KILL_GRACE_S
    _, status, usage = os.wait4(pid, 0)
    reply = {"exit": _exit_code(status), "cpu_s": usage.ru_utime + usage.ru_stime, "max_rss_mb": usage.ru_maxrss / 1024}
    with contextlib.suppress(OSError):
        conn.sendall(json.dumps(reply).encode() + b"\n")


def serve(address: str, preload: Sequence[str] = PRELOAD) -> None:
    """Import `preload`, then fork a waiter per connection on the Unix socket `address`, until SIGTERM."""
    os.environ.pop(SERVER_ENV, None)  # the preloaded stages package must not hand itself off
    for name in preload:
        with contextlib.suppress(ImportError):  # e.g. a repository without diwa's stages
            importlib.import_module(name)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(address)
    listener.listen(64)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the waiters
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print("ready", flush=True)
    while True:
        conn, _ = listener.accept()
        if os.fork() == 0:
            listener.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            try:
                _serve_one(conn)
            finally:
                os._exit(0)
        conn.close()


@contextlib.contextmanager
def stage_server(root: Path, env: Mapping[str, str], preload: Sequence[str] = PRELOAD) -> Iterator[dict[str, str]]:
    """Run a stage server for the stages of `root`; yield `env` plus the variable that routes stages to it.

    Yields `env` unchanged where no stage could use one (`root` has no stages package handing off to
    pipelines/prefork.py) or where it fails to start.
    """
    if not (root / "stages" / "__init__.py").is_file() or not (root / "pipelines" / "prefork.py").is_file():
        yield dict(env)
        return
    folder = tempfile.mkdtemp(prefix="diwa-stages-")  # short: a Unix socket's path has ~100 characters
    address = os.path.join(folder, "server.sock")
    from pipelines.lifeline import tie_to_this_process
    from pipelines.stage import stage_env  # the environment the stage processes get: imports see the same

    proc = subprocess.Popen([sys.executable, "-m", "pipelines.prefork", address, *preload], cwd=root,
                            env=stage_env(env), stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    tie_to_this_process(proc.pid)  # it stops even if the flow is SIGKILLed (stages in flight finish, as before)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
        line = proc.stdout.readline() if ready else ""  # type: ignore[union-attr]
        if line.strip() != "ready":  # it failed to start: the stages run without it, as plain processes
            yield dict(env)
            return
        yield {**env, SERVER_ENV: address}
    finally:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        if proc.poll() is None:
            proc.kill()
        with contextlib.suppress(OSError):
            os.unlink(address)
        with contextlib.suppress(OSError):
            os.rmdir(folder)


if __name__ == "__main__":  # python -m pipelines.prefork SOCKET [MODULE ...]: the modules to import first
    serve(sys.argv[1], sys.argv[2:] or PRELOAD)

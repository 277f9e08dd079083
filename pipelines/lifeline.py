"""Child processes that end with this one, however it ends (SIGKILL included): one watchdog process per child.

The watchdog reads a pipe whose write end only this process holds; when this process is gone the kernel
closes it, the watchdog reads EOF and stops the child (SIGTERM, then SIGKILL) unless it already ended.
Run as a script, this file is that watchdog: `python -P lifeline.py PID START pid|group GRACE_S`.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from typing import Any

from diwa.tracking import process_start

_HELD: list[Any] = []  # the pipes' write ends and the watchdogs, kept for as long as this process lives


def tie_to_this_process(pid: int, group: bool = False, grace_s: float = 10.0) -> None:
    """Make process `pid` (its whole process group if `group`) stop when this process ends, even by SIGKILL."""
    started = process_start(pid)
    if started is None:  # already gone
        return
    read_end, write_end = os.pipe()  # not inherited by other children (PEP 446)
    try:
        watchdog = subprocess.Popen([sys.executable, "-P", os.path.abspath(__file__), str(pid), started,
                                     "group" if group else "pid", str(grace_s)], stdin=read_end,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    finally:
        os.close(read_end)
    _HELD.extend((write_end, watchdog))


def start_ephemeral_api() -> None:
    """Without PREFECT_API_URL, start Prefect's temporary API server now and tie it to this process."""
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import get_current_settings

    settings = get_current_settings()
    if settings.api.url or not settings.server.ephemeral.enabled:
        return
    server = SubprocessASGIServer()  # the instance Prefect's clients use (and stop at exit) from now on
    server.start()
    if server.server_process is not None:
        tie_to_this_process(server.server_process.pid)


def watch(pid: int, started: str, group: bool, grace_s: float) -> None:
    """Wait for EOF on stdin (the parent is gone), then SIGTERM `pid` (or its group), SIGKILL after `grace_s`."""
    sys.stdin.buffer.read()
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if process_start(pid) != started:  # ended (or the pid is another process's now)
            return
        with contextlib.suppress(ProcessLookupError):
            (os.killpg if group else os.kill)(pid, sig)
        deadline = time.monotonic() + grace_s
        while process_start(pid) == started and time.monotonic() < deadline:
            time.sleep(0.1)


if __name__ == "__main__":
    watch(int(sys.argv[1]), sys.argv[2], sys.argv[3] == "group", float(sys.argv[4]))

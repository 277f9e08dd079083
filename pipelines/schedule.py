"""Scheduled retraining: serve the pipeline flow as Prefect deployments against a real Prefect API.

  python -m pipelines.schedule [--cron "0 3 * * *"] [--timezone ZONE] [--poll-interval 600] [--port 4200]
                               [--stages NAME ...] [--task-runner threads|dask] [--retries N] ...

Two deployments of the one flow `diwa-pipeline`:
  diwa-pipeline/scheduled  on a cron schedule (default 03:00 every day, UTC unless a timezone is given);
  diwa-pipeline/new-data   every `poll_interval_s`, with only_if_new_data=True: it compares the data
                           fingerprint (md5s DVC records for the collect stages' outputs and for
                           `dvc add`-ed data) with the one the last pipeline run recorded in MLflow,
                           and runs the pipeline only when it changed.
The ephemeral API cannot schedule, so without PREFECT_API_URL this starts `prefect server start`
on loopback, waits until it is healthy, serves, and stops the server on exit (SIGINT or SIGTERM), or
by a watchdog process when this one is gone without stopping it (SIGKILL).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from diwa.errors import DiwaError
from pipelines.flow import add_runner_arguments, build_flow, check_inputs, check_runner_arguments
from pipelines.lifeline import tie_to_this_process

DEFAULT_CRON = "0 3 * * *"
DEFAULT_PORT = 4200
DEFAULT_POLL_S = 600
CRON_DEPLOYMENT = "scheduled"
NEW_DATA_DEPLOYMENT = "new-data"
SERVER_LOG = ".dvc/tmp/prefect-server.log"
SERVER_PID = ".dvc/tmp/prefect-server.pid"  # while the server started here runs


class ScheduleError(DiwaError):
    """A bad schedule, or no Prefect API to serve against."""


def check_cron(cron: str, tz: str | None = None) -> str:
    """Return `cron` if Prefect accepts it (five fields, e.g. '0 3 * * *'), else raise ScheduleError."""
    from pydantic import ValidationError

    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron, timezone=tz)
    except ValidationError as err:
        reason = err.errors()[0]["msg"].removeprefix("Value error, ")
        raise ScheduleError(f"--cron {cron!r}{f' --timezone {tz!r}' if tz else ''}: {reason} "
                            "(expected five fields: minute hour day-of-month month day-of-week)") from None
    return cron


def healthy(api_url: str, timeout_s: float = 2.0) -> bool:
    """Whether a Prefect API answers GET <api_url>/health."""
    import httpx

    try:
        return httpx.get(f"{api_url.rstrip('/')}/health", timeout=timeout_s).status_code == 200
    except httpx.HTTPError:
        return False


def _port_busy(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        return s.connect_ex((host, port)) == 0


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def _stop(proc: subprocess.Popen[bytes], grace_s: float = 20.0) -> None:
    """SIGTERM the server's process group (uvicorn and services), SIGKILL after `grace_s`."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@contextlib.contextmanager
def prefect_api(root: Path, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                timeout_s: float = 120.0) -> Iterator[str]:
    """Yield a healthy Prefect API URL: PREFECT_API_URL if set, else a `prefect server` started here."""
    configured = os.environ.get("PREFECT_API_URL", "").strip()
    if configured:
        if not healthy(configured, timeout_s=10):
            raise ScheduleError(f"PREFECT_API_URL={configured}: no healthy Prefect API there")
        yield configured
        return
    url = f"http://{host}:{port}/api"
    if _port_busy(host, port):
        raise ScheduleError(f"{host}:{port} is in use: choose --port, or export PREFECT_API_URL={url} "
                            "if a Prefect server is already running there")
    log_path = root / SERVER_LOG
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("ab") as log:
        proc = subprocess.Popen([str(Path(sys.executable).parent / "prefect"), "server", "start", "--host", host,
                                 "--port", str(port)], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)  # telemetry off: pipelines/__init__
    tie_to_this_process(proc.pid, group=True)  # stopped even if this process is SIGKILLed (no `finally` then)
    pid_path = root / SERVER_PID
    pid_path.write_text(f"{proc.pid}\n")
    try:
        deadline = time.monotonic() + timeout_s
        while not healthy(url):
            if proc.poll() is not None:
                raise ScheduleError(f"prefect server exited with code {proc.returncode}; "
                                    f"{log_path} ends with:\n{_tail(log_path)}")
            if time.monotonic() > deadline:
                raise ScheduleError(f"prefect server on {url} not healthy after {timeout_s:.0f} s "
                                    f"(raise --server-timeout); {log_path} ends with:\n{_tail(log_path)}")
            time.sleep(0.5)
        yield url
    finally:
        _stop(proc)
        pid_path.unlink(missing_ok=True)


def deployments(flow: Any, root: Path, cron: str, poll_interval_s: float, timezone: str | None = None,
                parameters: dict[str, Any] | None = None) -> list[Any]:
    """The cron deployment and (unless poll_interval_s is 0) the new-data polling deployment."""
    from prefect.client.schemas.schedules import CronSchedule

    params = {"repo": str(root), **(parameters or {})}
    out = [flow.to_deployment(name=CRON_DEPLOYMENT, schedule=CronSchedule(cron=cron, timezone=timezone),
                              parameters=params, paused=False, concurrency_limit=1, tags=["diwa", "scheduled"],
                              description=f"the DVC pipeline on cron {cron!r}; DVC skips what is up to date")]
    if poll_interval_s > 0:
        out.append(flow.to_deployment(name=NEW_DATA_DEPLOYMENT, interval=poll_interval_s,
                                      parameters={**params, "only_if_new_data": True}, paused=False,
                                      concurrency_limit=1, tags=["diwa", "new-data"],
                                      description="runs the pipeline when the collect stages' data changed"))
    return out


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def serve_pipeline(flow: Any, root: Path, cron: str = DEFAULT_CRON, poll_interval_s: float = DEFAULT_POLL_S,
                   timezone: str | None = None, parameters: dict[str, Any] | None = None, host: str = "127.0.0.1",
                   port: int = DEFAULT_PORT, server_timeout_s: float = 120.0) -> None:
    """Serve the deployments until SIGINT/SIGTERM, starting (and then stopping) a Prefect server if needed."""
    from prefect import serve
    from prefect.settings import PREFECT_API_URL, temporary_settings

    check_cron(cron, timezone)
    if poll_interval_s < 0:
        raise ScheduleError("--poll-interval: must be >= 0 (0 turns the new-data trigger off)")
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # a supervisor's stop also stops our server
    try:
        with prefect_api(root, host, port, server_timeout_s) as url:
            os.environ["PREFECT_API_URL"] = url  # for the flow-run subprocesses the runner starts
            os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), os.environ.get("PYTHONPATH")) if p)
            print(f"serving {flow.name} on {url}: cron {cron!r}"
                  + (f", new-data check every {poll_interval_s:g} s" if poll_interval_s > 0 else ""), flush=True)
            with temporary_settings(updates={PREFECT_API_URL: url}):
                serve(*deployments(flow, root, cron, poll_interval_s, timezone, parameters),
                      print_starting_message=False)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `python -m pipelines.schedule`."""
    parser = argparse.ArgumentParser(prog="python -m pipelines.schedule", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cron", default=DEFAULT_CRON,
                        help=f"cron schedule of the pipeline (default {DEFAULT_CRON!r})")
    parser.add_argument("--timezone", help="IANA timezone of the cron schedule, e.g. Europe/Berlin (default UTC)")
    parser.add_argument("--poll-interval", type=float, default=float(DEFAULT_POLL_S),
                        help=f"seconds between new-data checks (default {DEFAULT_POLL_S}; 0 turns the trigger off)")
    parser.add_argument("--stages", nargs="+", metavar="NAME", help="schedule only these stages and their upstream")
    parser.add_argument("--host", default="127.0.0.1",
                        help="host of the Prefect server started here (default loopback)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"port of the Prefect server started here (default {DEFAULT_PORT})")
    parser.add_argument("--server-timeout", type=float, default=120.0,
                        help="seconds to wait for that server to become healthy (default 120)")
    add_runner_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: check every flag, serve until SIGINT/SIGTERM; exit 0, or 2 on bad input or no Prefect API."""
    args = build_parser().parse_args(argv)
    try:
        check_runner_arguments(args)
        check_cron(args.cron, args.timezone)
        root = check_inputs(args.repo, args.stages, None)
        flow = build_flow(args.task_runner, args.max_workers, args.dask_address)
        parameters = {"stages": args.stages, "retries": args.retries, "retry_delay_s": args.retry_delay,
                      "stage_server": args.stage_server}
        serve_pipeline(flow, root, cron=args.cron, poll_interval_s=args.poll_interval, timezone=args.timezone,
                       parameters=parameters, host=args.host, port=args.port, server_timeout_s=args.server_timeout)
    except DiwaError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reliability audit of the tiny DAG, re-run as a new user would meet each fault; one verdict per case.

  python scripts/faults.py [--keep DIR] [--only PATTERN] [--jobs N] [--list]

It copies the repository (tracked and unignored files) into a temporary folder, sets the tiny params of
tests/test_pipeline.py (one seed, no online baseline), runs `dvc repro` there once (DIWA_TORCH_THREADS=1),
and then runs every case in its own copy of that finished repository: a damaged file, a bad param, a kill
at the wrong moment, then the command a user would type, as a subprocess with a timeout.

Verdicts:
  clean          refusals: non-zero exit, stderr's last line is its only `error:` line, no `Traceback`, and
                 nothing under data/ changed; recoveries: success with the expected recovery
  traceback      a `Traceback` on stderr or stdout
  silent         exit 0 where the command must fail
  lost           an artifact under data/ was changed, left partial or written where nothing may be
  no-error-line  failed without a traceback, but not with exactly one closing `error:` line
  failed         a recovery case did not recover (say, failed with an error line where it must succeed)
  hung           ran past its timeout
  harness        the case itself could not be set up (a fault of this script or of the base DAG)

--keep DIR keeps the work in DIR (DIR/base is the finished DAG, DIR/cases/<case> each case's copy) and reuses
a finished DIR/base on the next run. --only PATTERN runs the cases whose name the regular expression matches.
Exit code 0 when every case is clean, 1 otherwise.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from diwa import paths

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
BIN = Path(sys.executable).parent
BASE_DONE = ".faults-base-ok"
SKILL, OTHER = "open_drawer", "turn_on_led"

# tests/tiny_params.yaml (test_pipeline's tiny scale), with one seed and without the online baseline (the cases need
# neither)
TINY: dict[str, Any] = {**yaml.safe_load((REPO / "tests" / "tiny_params.yaml").read_text()),
                        "seeds": [0], "online": {"skills": []}}

WORLD_MODEL, DYNAMICS, RESUME = paths.WORLD_MODEL, paths.DYNAMICS, paths.WORLD_MODEL_RESUME
BASE_POLICY, TUNED_POLICY = paths.policy(SKILL, 0, "base"), paths.policy(SKILL, 0, "finetuned")
CLASSIFIER, DEMOS, LATENTS = paths.classifier(SKILL), paths.demos(SKILL), paths.latents(SKILL)
EVAL_METRICS = paths.metrics("eval", paths.run_key(SKILL, 0))


# ----------------------------------------------------------------------------------------------- processes

@dataclass
class Proc:
    """What a command did."""
    args: list[str]
    rc: int | None
    stdout: str
    stderr: str
    seconds: float
    timed_out: bool = False

    @property
    def lines(self) -> list[str]:
        return self.stderr.strip().splitlines()

    @property
    def last(self) -> str:
        return self.lines[-1] if self.lines else ""

    def tail(self, n: int = 6) -> str:
        text = self.stderr.strip() or self.stdout.strip()
        return "\n".join(text.splitlines()[-n:])


_LIVE: set[int] = set()  # process groups started here and not yet reaped, killed on an interrupt
_LIVE_LOCK = threading.Lock()


def _killpg(pid: int, sig: int = signal.SIGKILL) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def spawn(args: Sequence[str], cwd: Path, env: dict[str, str], stdout: Any = subprocess.PIPE,
          stderr: Any = subprocess.PIPE) -> subprocess.Popen[str]:
    """Start a command in its own process group (so a timeout or a kill reaches its children too)."""
    proc = subprocess.Popen(list(args), cwd=cwd, env=env, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    with _LIVE_LOCK:
        _LIVE.add(proc.pid)
    return proc


def reap(proc: subprocess.Popen[str]) -> None:
    with _LIVE_LOCK:
        _LIVE.discard(proc.pid)


def run(args: Sequence[str], cwd: Path, env: dict[str, str], timeout: float = 300) -> Proc:
    """Run a command to its end (or kill its process group after `timeout` seconds)."""
    start = time.monotonic()
    proc = spawn(args, cwd, env)
    try:
        out, err = proc.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        _killpg(proc.pid)
        out, err = proc.communicate()
        timed_out = True
    finally:
        reap(proc)
    return Proc(list(args), proc.returncode, out or "", err or "", time.monotonic() - start, timed_out)


def stage(name: str, *args: str) -> list[str]:
    return [PY, "-m", f"stages.{name}", *args]


def diwa(*args: str) -> list[str]:
    return [str(BIN / "diwa"), *args]


def dvc(*args: str) -> list[str]:
    return [str(BIN / "dvc"), *args]


def base_env(root: Path) -> dict[str, str]:
    """A new user's environment in the copy `root`: its own code, the venv first on PATH, no tracking override."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("MLFLOW_", "DVC_", "DIWA_", "PREFECT_")) and k != "PYTHONPATH"}
    env.update({"PYTHONPATH": os.pathsep.join([str(root / "src"), str(root)]),
                "PATH": os.pathsep.join([str(BIN), env.get("PATH", "")]),
                "DIWA_TORCH_THREADS": "1", "DVC_NO_ANALYTICS": "1", "MPLBACKEND": "Agg",
                "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
                "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
                "GIT_AUTHOR_NAME": "faults", "GIT_AUTHOR_EMAIL": "faults@localhost",
                "GIT_COMMITTER_NAME": "faults", "GIT_COMMITTER_EMAIL": "faults@localhost"})
    return env


def dead_pid() -> int:
    """The pid of a process that has just exited (not reused this soon)."""
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


# ------------------------------------------------------------------------------------------------ the base DAG

def copy_repo(dest: Path) -> None:
    """The repository's tracked and unignored files (tests/conftest.py's copy_repo)."""
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, dest / name)


def tiny_params(root: Path) -> None:
    params = yaml.safe_load((root / "params.yaml").read_text())
    for section, values in TINY.items():
        if isinstance(values, dict):
            params[section].update(values)
        else:
            params[section] = values
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def build_base(work: Path) -> Path:
    """The finished tiny DAG in work/base (reused when a previous run finished it)."""
    base = work / "base"
    if (work / BASE_DONE).exists() and base.is_dir():
        print(f"reusing the finished tiny DAG in {base}", flush=True)
        return base
    (work / BASE_DONE).unlink(missing_ok=True)
    shutil.rmtree(base, ignore_errors=True)
    base.mkdir(parents=True)
    copy_repo(base)
    tiny_params(base)
    (base / "dvc.lock").unlink(missing_ok=True)
    env = base_env(base)
    for args in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "tiny DAG"]):
        subprocess.run(args, cwd=base, env=env, check=True, capture_output=True)
    print(f"building the tiny DAG in {base} (dvc repro) ...", flush=True)
    proc = run(dvc("repro"), base, env, timeout=1500)
    (work / "base-repro.log").write_text(proc.stdout + proc.stderr)
    if proc.rc != 0:
        raise SystemExit(f"dvc repro of the tiny DAG failed (rc {proc.rc}, {proc.seconds:.0f} s); "
                         f"see {work / 'base-repro.log'}:\n{proc.tail(15)}")
    subprocess.run(["git", "add", "-A"], cwd=base, env=env, check=True, capture_output=True)  # dvc.lock
    subprocess.run(["git", "commit", "-qm", "tiny DAG, reproduced"], cwd=base, env=env, capture_output=True)
    (work / BASE_DONE).write_text(f"{proc.seconds:.0f}\n")
    print(f"tiny DAG built in {proc.seconds:.0f} s", flush=True)
    return base


def copy_base(base: Path, dest: Path) -> None:
    """A fresh copy of the finished repository: code, params, .git, DVC cache, data/, mlflow.db (no MLflow
    artifacts: runs in a copy log theirs under the base's mlartifacts/, where the experiment points)."""
    def ignore(folder: str, names: list[str]) -> set[str]:
        here = Path(folder)
        if here == base:
            return {"mlartifacts"} & set(names)
        if here == base / ".dvc":
            return {"tmp"} & set(names)  # the cache stays: without it DVC takes every stage as changed
        return set()

    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(base, dest, symlinks=True, ignore=ignore)


# ----------------------------------------------------------------------------------------------- checks

def snapshot(root: Path) -> dict[str, str]:
    """sha1 of every file under data/ (relative path -> digest)."""
    out = {}
    for path in sorted((root / "data").rglob("*")):
        if path.is_file():
            out[str(path.relative_to(root))] = hashlib.sha1(path.read_bytes()).hexdigest()
    return out


def changes(before: dict[str, str], after: dict[str, str]) -> list[str]:
    return ([f"+{k}" for k in after if k not in before] + [f"-{k}" for k in before if k not in after]
            + [f"~{k}" for k in before if k in after and before[k] != after[k]])


def db_rows(db: Path, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
    if not db.exists():
        return []
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30) as con:
        return con.execute(sql, tuple(args)).fetchall()


def registered_versions(root: Path, name: str) -> int:
    try:
        return db_rows(root / "mlflow.db", "select count(*) from model_versions where name = ?", [name])[0][0]
    except sqlite3.OperationalError:  # no registry tables yet
        return 0


def runs_named(db: Path, name: str) -> list[tuple[str, str]]:
    """(run id, status) of the MLflow runs called `name`, oldest first."""
    return [(r[0], r[1]) for r in db_rows(db, "select run_uuid, status from runs where name = ? order by start_time",
                                           [name])]


def short(text: str, n: int = 100) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[:n - 3] + "..."


# ----------------------------------------------------------------------------------------------- cases

@dataclass
class Result:
    name: str
    expected: str
    got: str
    verdict: str
    tail: str = ""
    seconds: float = 0.0


@dataclass
class Ctx:
    """One case's copy of the finished DAG."""
    name: str
    expected: str
    root: Path
    env: dict[str, str]
    start: float = field(default_factory=time.monotonic)

    def run(self, args: Sequence[str], timeout: float = 300, env: dict[str, str] | None = None) -> Proc:
        return run(args, self.root, env or self.env, timeout)

    def result(self, verdict: str, got: str, tail: str = "", name: str | None = None,
               expected: str | None = None) -> Result:
        """A verdict, with the copy's own path dropped from what the command said (paths read as in the repo)."""
        here = f"{self.root}{os.sep}"
        return Result(name or self.name, expected or self.expected, short(got.replace(here, ""), 200), verdict,
                      tail.replace(here, ""), time.monotonic() - self.start)

    def p(self, rel: str) -> Path:
        return self.root / rel


@dataclass
class Case:
    name: str
    expected: str
    body: Callable[[Ctx], Result | list[Result]]
    copy: bool = True  # runs in its own copy of the finished DAG


def judge_refusal(ctx: Ctx, proc: Proc, before: dict[str, str], extra: Callable[[], str | None] | None = None
                  ) -> Result:
    """The verdict of a command that must fail with one error line and leave data/ as it was."""
    changed = changes(before, snapshot(ctx.root))
    lines = proc.lines
    errors = [line for line in lines if line.startswith("error:")]
    problem = extra() if extra is not None else None
    if proc.timed_out:
        return ctx.result("hung", f"killed after {proc.seconds:.0f} s", proc.tail())
    if "Traceback" in proc.stderr or "Traceback" in proc.stdout:
        return ctx.result("traceback", f"rc {proc.rc}: {proc.last}", proc.tail(12))
    if proc.rc == 0:
        return ctx.result("silent", "rc 0" + (f", changed {', '.join(changed[:3])}" if changed else ""), proc.tail())
    if changed or problem:
        return ctx.result("lost", short("; ".join(filter(None, [problem, ", ".join(changed[:4])])), 100),
                          proc.tail())
    if not proc.last.startswith("error:") or len(errors) != 1:
        return ctx.result("no-error-line", f"rc {proc.rc}, {len(errors)} error lines: {proc.last}",
                          proc.tail())
    return ctx.result("clean", f"rc {proc.rc}: {proc.last}", proc.tail(3))


def refusal(name: str, expected: str, args: Sequence[str], setup: Callable[[Ctx], None] | None = None,
            extra: Callable[[Ctx], str | None] | None = None, timeout: float = 300, copy: bool = True) -> Case:
    """A case where `args` must fail with one error line and change nothing under data/ (after `setup`)."""
    def body(ctx: Ctx) -> Result:
        if setup is not None:
            setup(ctx)
        before = snapshot(ctx.root)
        proc = ctx.run(args, timeout)
        return judge_refusal(ctx, proc, before, (lambda: extra(ctx)) if extra is not None else None)

    return Case(name, expected, body, copy)


def judge_success(ctx: Ctx, proc: Proc, checks: Callable[[], str | None], done: str = "") -> Result:
    """The verdict of a command that must succeed; `checks` says what is wrong with its recovery (None: fine)."""
    if proc.timed_out:
        return ctx.result("hung", f"killed after {proc.seconds:.0f} s", proc.tail())
    if "Traceback" in proc.stderr or "Traceback" in proc.stdout:
        return ctx.result("traceback", f"rc {proc.rc}: {proc.last}", proc.tail(12))
    if proc.rc != 0:
        return ctx.result("failed", f"rc {proc.rc}: {proc.last}", proc.tail())
    problem = checks()
    if problem:
        return ctx.result("lost" if problem.startswith("lost:") else "failed",
                          short(problem.removeprefix("lost:").strip(), 100), proc.tail())
    return ctx.result("clean", done, proc.tail(3))


# --- file surgery (in this process; h5py, numpy and torch are imported when first needed)

def h5_edit(path: Path, edit: Callable[[Any], None]) -> None:
    import h5py

    with h5py.File(path, "a") as f:
        edit(f)


def _replace(group: Any, name: str, array: Any) -> None:
    del group[name]
    group.create_dataset(name, data=array)


def h5_nan_action(f: Any) -> None:
    actions = f["data/demo_1/actions"][()]
    actions[2, 0] = float("nan")
    _replace(f["data/demo_1"], "actions", actions)


def h5_bytes_actions(f: Any) -> None:
    import numpy as np

    actions = f["data/demo_0/actions"][()]
    _replace(f["data/demo_0"], "actions", np.array([[b"%.3f" % v for v in row] for row in actions], dtype="S8"))


def h5_six_d_actions(f: Any) -> None:
    _replace(f["data/demo_1"], "actions", f["data/demo_1/actions"][()][:, :6])


def h5_three_d_scene(f: Any) -> None:
    scene = f["data/demo_1/obs/scene"][()]
    _replace(f["data/demo_1/obs"], "scene", scene[:, :, None])


def h5_no_episodes(f: Any) -> None:
    for name in list(f["data"]):
        del f["data"][name]
    f["data"].attrs["episodes"] = 0
    f["data"].attrs["total"] = 0


def damage(path: Path, how: str) -> None:
    """corrupt (random bytes over the first KiB), zeroed (a KiB of zeros mid-file), truncated (the first half),
    empty, missing."""
    if how == "missing":
        path.unlink()
        return
    data = path.read_bytes()
    if how == "corrupt":
        data = os.urandom(1024) + data[1024:]
    elif how == "zeroed":  # bit rot inside the stored tensors: the zip's CRCs no longer match
        middle = len(data) // 2
        data = data[:middle] + bytes(1024) + data[middle + 1024:]
    elif how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = b""
    else:
        raise ValueError(how)
    path.write_bytes(data)


def plant_nan(path: Path) -> None:
    """Set one weight of a checkpoint to NaN (the first floating tensor whose key names a weight)."""
    import torch

    ckpt = torch.load(path, weights_only=True)
    found: list[tuple[str, Any]] = []

    def walk(obj: Any, key: str) -> None:
        if isinstance(obj, torch.Tensor) and obj.is_floating_point() and obj.numel():
            found.append((key, obj))
        elif isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{key}.{k}")
        elif isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                walk(v, f"{key}.{i}")

    walk(ckpt, "")
    key, tensor = next(((k, t) for k, t in found if "weight" in k), found[0])
    tensor.view(-1)[0] = float("nan")
    torch.save(ckpt, path)


class _Payload:
    """Pickles as a call to os.system: what weights_only=True must refuse to run."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (self.command,))


def plant_pickle(path: Path, marker: Path) -> None:
    import torch

    torch.save({"model": _Payload(f"touch {marker}"), "config": {}}, path)


def edit_params(root: Path, edit: Callable[[dict[str, Any]], None]) -> None:
    params = yaml.safe_load((root / "params.yaml").read_text())
    edit(params)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def loads_as_checkpoint(root: Path, rel: str) -> str | None:
    """None if `rel` loads with torch.load(weights_only=True) and holds only finite tensors, else the problem."""
    code = ("import sys, torch; from diwa.guards import find_nonfinite_tensor; "
            "c = torch.load(sys.argv[1], weights_only=True); f = find_nonfinite_tensor(c); "
            "print(f or 'ok')")
    proc = run([PY, "-c", code, str(root / rel)], root, base_env(root), timeout=120)
    if proc.rc != 0:
        return f"{rel} does not load: {short(proc.last, 60)}"
    return None if proc.stdout.strip() == "ok" else f"{rel}: {proc.stdout.strip()}"


# --- the cases

def nan_training() -> list[Case]:
    expected = "error line, nothing written"
    return [
        refusal("nan/pretrain_policy lr=1e6", expected,
                stage("pretrain_policy", "--skill", SKILL, "--seed", "0", "--set", "policy.lr=1e6",
                      "--set", "policy.lr_final=1e6")),
        refusal("nan/train_dynamics lr=1e6", expected, stage("train_dynamics", "--set", "dynamics.lr=1e6")),
        refusal("nan/train_classifier lr=1e6", expected,
                stage("train_classifier", "--skill", SKILL, "--set", "classifier.lr=1e6")),
        refusal("nan/train_world_model lr=1e6", expected,
                stage("train_world_model", "--set", "world_model.lr=1e6")),
        refusal("nan-ckpt/base policy -> finetune", "refused: error line",
                stage("finetune", "--skill", SKILL, "--seed", "0"), setup=lambda c: plant_nan(c.p(BASE_POLICY))),
        refusal("nan-ckpt/world model -> encode_demos", "refused: error line",
                stage("encode_demos", "--skill", SKILL), setup=lambda c: plant_nan(c.p(WORLD_MODEL))),
        refusal("nan-ckpt/dynamics -> finetune", "refused: error line",
                stage("finetune", "--skill", SKILL, "--seed", "0"), setup=lambda c: plant_nan(c.p(DYNAMICS))),
        nan_finetuned_evaluate(),
    ]


def nan_finetuned_evaluate() -> Case:
    def body(ctx: Ctx) -> Result:
        plant_nan(ctx.p(TUNED_POLICY))
        versions = registered_versions(ctx.root, f"diwa-{SKILL}")
        before = snapshot(ctx.root)
        proc = ctx.run(stage("evaluate", "--skill", SKILL, "--seed", "0"))

        def registered() -> str | None:
            now = registered_versions(ctx.root, f"diwa-{SKILL}")
            return f"registered: diwa-{SKILL} versions {versions} -> {now}" if now != versions else None

        return judge_refusal(ctx, proc, before, registered)

    return Case("nan-ckpt/finetuned policy -> evaluate", "refused, not registered", body)


def fresh_store_race(trials: int = 3) -> Case:
    def body(ctx: Ctx) -> Result:
        problems, tails = [], []
        for trial in range(trials):
            db = ctx.root / f"fresh{trial}.db"
            env = dict(ctx.env, MLFLOW_TRACKING_URI=f"sqlite:///{db}")
            procs = [spawn(stage("collect_demos", "--skill", skill, "--set", "demos.episodes=1"), ctx.root, env)
                     for skill in (SKILL, OTHER)]
            outs = []
            for proc in procs:
                try:
                    out, err = proc.communicate(timeout=300)
                except subprocess.TimeoutExpired:
                    _killpg(proc.pid)
                    out, err = proc.communicate()
                reap(proc)
                outs.append((proc.returncode, out, err))
            for rc, out, err in outs:
                if "Traceback" in err or "Traceback" in out:
                    return ctx.result("traceback", f"trial {trial + 1}: rc {rc}", "\n".join(err.splitlines()[-12:]))
                if rc != 0:
                    problems.append(f"trial {trial + 1}: rc {rc}")
                    tails.append("\n".join(err.splitlines()[-4:]))
            statuses = sorted(s for skill in (SKILL, OTHER) for _, s in runs_named(db, f"collect_demos@{skill}"))
            if statuses != ["FINISHED", "FINISHED"]:
                problems.append(f"trial {trial + 1}: runs {statuses}")
        if problems:
            return ctx.result("failed", short("; ".join(problems)), "\n".join(tails))
        return ctx.result("clean", f"{trials} trials: both stages ran, 2 FINISHED runs each")

    return Case("race/two collect_demos, fresh SQLite", "both succeed, 2 runs FINISHED", body)


def hdf5_cases() -> list[Case]:
    out = []
    for label, edit in (("NaN in actions", h5_nan_action), ("bytes actions", h5_bytes_actions),
                        ("6-D actions in one episode", h5_six_d_actions),
                        ("3-D scene in one episode", h5_three_d_scene)):
        setup = (lambda e: lambda c: h5_edit(c.p(DEMOS), e))(edit)
        out.append(refusal(f"h5/{label}: diwa inspect", "error line", diwa("inspect", DEMOS), setup=setup))
        out.append(refusal(f"h5/{label}: encode_demos", "error line, latents unchanged",
                           stage("encode_demos", "--skill", SKILL), setup=setup))
    out.append(refusal("h5/truncated: diwa inspect", "error line", diwa("inspect", DEMOS),
                       setup=lambda c: damage(c.p(DEMOS), "truncated")))
    return out


def skill_cases() -> list[Case]:
    return [
        refusal(f"skill/{OTHER} demos as {SKILL}'s -> encode_demos", "refused: error line",
                stage("encode_demos", "--skill", SKILL),
                setup=lambda c: shutil.copy2(c.p(paths.demos(OTHER)), c.p(DEMOS))),
        refusal(f"skill/{OTHER} latents as {SKILL}'s -> pretrain_policy", "refused: error line",
                stage("pretrain_policy", "--skill", SKILL, "--seed", "0"),
                setup=lambda c: shutil.copy2(c.p(f"data/latents/{OTHER}.hdf5"), c.p(LATENTS))),
    ]


def checkpoint_cases() -> list[Case]:
    finetune = stage("finetune", "--skill", SKILL, "--seed", "0")
    readers = (("world model", WORLD_MODEL, "encode_demos", stage("encode_demos", "--skill", SKILL)),
               ("dynamics", DYNAMICS, "finetune", finetune),
               ("policy", BASE_POLICY, "finetune", finetune),
               ("classifier", CLASSIFIER, "finetune", finetune))
    out = []
    for what, rel, reader, args in readers:
        for how in ("corrupt", "truncated", "empty", "missing"):
            out.append(refusal(f"ckpt/{how} {what} -> {reader}", "error line, nothing written", args,
                               setup=(lambda r, h: lambda c: damage(c.p(r), h))(rel, how)))
    out.append(refusal("ckpt/zeroed 1 KiB inside policy tensors -> finetune", "error line, nothing written", finetune,
                       setup=lambda c: damage(c.p(BASE_POLICY), "zeroed")))
    marker = "PWNED"
    out.append(refusal("ckpt/pickled payload world model -> encode_demos", "refused, payload not run",
                       stage("encode_demos", "--skill", SKILL),
                       setup=lambda c: plant_pickle(c.p(WORLD_MODEL), c.root / marker),
                       extra=lambda c: "the payload ran" if (c.root / marker).exists() else None))
    out.append(refusal("ckpt/pickled payload policy -> finetune", "refused, payload not run", finetune,
                       setup=lambda c: plant_pickle(c.p(BASE_POLICY), c.root / marker),
                       extra=lambda c: "the payload ran" if (c.root / marker).exists() else None))
    out += [resume_damaged("corrupt"), resume_damaged("truncated"), resume_bit_identical()]
    return out


SHORT_WM = ["--set", "world_model.steps=60", "--set", "world_model.val_every=30"]


def resume_damaged(how: str) -> Case:
    def body(ctx: Ctx) -> Result:
        checkpoint = ctx.p(RESUME)
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ctx.p(WORLD_MODEL), checkpoint)
        damage(checkpoint, how)
        old = snapshot(ctx.root)[WORLD_MODEL]
        proc = ctx.run(stage("train_world_model", *SHORT_WM))

        def checks() -> str | None:
            aside = checkpoint.with_name(checkpoint.name + ".corrupt")
            if not aside.exists():
                return "no .corrupt file set aside"
            if "warning:" not in proc.stderr:
                return "no warning line"
            if checkpoint.exists():
                return f"lost: {RESUME} left behind"
            if snapshot(ctx.root).get(WORLD_MODEL) == old:
                return "world_model.pt not rewritten"
            return loads_as_checkpoint(ctx.root, WORLD_MODEL)

        result = judge_success(ctx, proc, checks)
        if result.verdict == "clean":
            result.got = short(next((line for line in proc.lines if line.startswith("warning:")), ""), 100)
        return result

    return Case(f"resume/{how} resume checkpoint -> train_world_model", "set aside, trains from 0", body)


def resume_bit_identical() -> Case:
    args = stage("train_world_model", "--set", "world_model.steps=200", "--set", "world_model.checkpoint_every=10",
                 "--set", "world_model.val_every=50")

    def body(ctx: Ctx) -> Result:
        whole = ctx.run(args)
        if whole.rc != 0:
            return ctx.result("harness", f"uninterrupted run failed: rc {whole.rc}", whole.tail())
        reference = ctx.root / "uninterrupted.pt"
        shutil.move(ctx.p(WORLD_MODEL), reference)
        checkpoint = ctx.p(RESUME)
        killed = spawn(args, ctx.root, ctx.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 300
        while not checkpoint.exists() and killed.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        _killpg(killed.pid)
        killed.wait()
        reap(killed)
        if not checkpoint.exists():
            return ctx.result("harness", "no resume checkpoint when killed")
        resumed = ctx.run(args)

        def checks() -> str | None:
            if "resuming from" not in resumed.stdout + resumed.stderr:
                return "did not resume"
            if ctx.p(WORLD_MODEL).read_bytes() == reference.read_bytes():
                return None
            code = ("import sys, torch; a = torch.load(sys.argv[1], weights_only=True)['state_dict']; "
                    "b = torch.load(sys.argv[2], weights_only=True)['state_dict']; "
                    "print(sum(not torch.equal(a[k], b[k]) for k in a))")
            cmp = run([PY, "-c", code, str(reference), str(ctx.p(WORLD_MODEL))], ctx.root, ctx.env, timeout=120)
            return f"resumed model differs (bytes; tensors differing: {short(cmp.stdout or cmp.last, 40)})"

        result = judge_success(ctx, resumed, checks)
        if result.verdict == "clean":
            step = re.search(r"at step (\d+)", resumed.stdout + resumed.stderr)
            result.got = f"resumed at step {step.group(1) if step else '?'}: world_model.pt byte-identical"
        return result

    return Case("resume/kill -9, resume: bit-identical", "same world_model.pt as uninterrupted", body)


def report_cases() -> list[Case]:
    report = stage("report")

    def write(rel: str, text: str) -> Callable[[Ctx], None]:
        return lambda c: c.p(rel).write_text(text)

    finetune_metrics = f"data/metrics/finetune/{SKILL}/seed0.json"
    return [
        refusal("report/corrupt eval metrics", "error line, report unchanged", report,
                setup=write(EVAL_METRICS, '{"base": {"success_rate": 0.5, "succ')),
        refusal("report/empty eval metrics", "error line, report unchanged", report, setup=write(EVAL_METRICS, "")),
        refusal("report/incomplete eval metrics", "error line, report unchanged", report,
                setup=write(EVAL_METRICS, json.dumps({"base": {"success_rate": 0.5}}))),
        refusal("report/missing eval metrics", "error line, report unchanged", report,
                setup=lambda c: c.p(EVAL_METRICS).unlink()),
        refusal("report/corrupt finetune metrics", "error line, report unchanged", report,
                setup=write(finetune_metrics, "[1, 2")),
        refusal("report/corrupt classifier metrics", "error line, report unchanged", report,
                setup=write(f"data/metrics/classifier/{SKILL}.json", "\x00\x01garbage")),
        refusal("report/empty world model metrics", "error line, report unchanged", report,
                setup=write("data/metrics/world_model.json", "")),
    ]


def params_cases() -> list[Case]:
    def params_file(edit: Callable[[dict[str, Any]], None]) -> Callable[[Ctx], None]:
        return lambda c: edit_params(c.root, edit)

    def unknown_option(p: dict[str, Any]) -> None:
        p["play"]["agent_options"]["fumbel_prob"] = 0.2

    def misspelt(p: dict[str, Any]) -> None:
        p["dynamcs"] = p.pop("dynamics")

    def unknown_key(p: dict[str, Any]) -> None:
        p["play"]["episodez"] = 3

    def garbage(c: Ctx) -> None:
        c.p("params.yaml").write_text("play: [episodes: 3\n  steps_per_episode: : 60\n\t- x")

    one = "error line"
    cases = [
        refusal("params/unknown key in play.agent_options", one, stage("collect_play"),
                setup=params_file(unknown_option)),
        refusal("params/out-of-range agent option", one,
                stage("collect_play", "--set", "play.agent_options.fumble_prob=2")),
        agent_option_override(),
        refusal("params/misspelt section dynamcs -> train_dynamics", one, stage("train_dynamics"),
                setup=params_file(misspelt)),
        refusal("params/--seed -1", one, stage("pretrain_policy", "--skill", SKILL, "--seed", "-1")),
        refusal("experts/--noise -1", one, diwa("experts", "--episodes", "1", "--noise", "-1")),
        refusal("experts/--skills fly", one, diwa("experts", "--episodes", "1", "--skills", "fly")),
        refusal("params/unknown key in a section (file)", one, stage("collect_play"), setup=params_file(unknown_key)),
        refusal("params/unknown key in a section (--set)", one,
                stage("collect_demos", "--skill", SKILL, "--set", "demos.nope=1")),
        refusal("params/wrong type", one, stage("collect_play", "--set", "play.episodes=many")),
        refusal("params/garbage YAML", one, stage("collect_play"), setup=garbage),
        refusal("params/override outside the stage's sections", one,
                stage("collect_play", "--set", "finetune.envs=2")),
    ]
    for rest in (("collect_play", "play.episodes=0"), ("train_world_model", "world_model.kl_balance=2"),
                 ("finetune", "finetune.gamma=1.5", "--skill", SKILL),
                 ("pretrain_policy", "policy.time_dim=3", "--skill", SKILL),
                 ("train_classifier", "classifier.positive_fraction=1", "--skill", SKILL)):
        name, override, *more = rest
        cases.append(refusal(f"params/out of range {override}", one, stage(name, *more, "--set", override)))
    return cases


def agent_option_override() -> Case:
    def body(ctx: Ctx) -> Result:
        old = snapshot(ctx.root).get("data/play.hdf5")
        proc = ctx.run(stage("collect_play", "--set", "play.agent_options.fumble_prob=0.2"))

        def checks() -> str | None:
            if snapshot(ctx.root).get("data/play.hdf5") == old:
                return "data/play.hdf5 not rewritten"
            inspect = ctx.run(diwa("inspect", "data/play.hdf5", "--kind", "play"))
            return None if inspect.rc == 0 else f"lost: the new play.hdf5 fails inspect: {short(inspect.last, 60)}"

        return judge_success(ctx, proc, checks, "rc 0: data/play.hdf5 rewritten, passes diwa inspect")

    return Case("params/--set play.agent_options.fumble_prob=0.2", "works: play.hdf5 rewritten", body)


def missing_upstream_cases() -> list[Case]:
    out = []
    for rel, name, args in ((LATENTS, "pretrain_policy", ["--skill", SKILL, "--seed", "0"]),
                            ("data/play.hdf5", "train_dynamics", []),
                            (DEMOS, "encode_demos", ["--skill", SKILL])):
        out.append(refusal(f"missing/{rel} -> {name}", "error line", stage(name, *args),
                           setup=(lambda r: lambda c: c.p(r).unlink())(rel)))
    return out


def descendants(pid: int) -> dict[int, str]:
    """Every live descendant of `pid` (pid -> command line), from /proc."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rpartition(")")[2].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = {}, [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            try:
                out[child] = (Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip())
            except OSError:
                continue
            todo.append(child)
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def listen_addresses(pid: int) -> list[str]:
    """host:port of the TCP sockets `pid` listens on."""
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        return []
    out = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if cols[3] != "0A" or cols[9] not in inodes:  # 0A: LISTEN
                continue
            host, port = cols[1].split(":")
            if v6:
                addr = "::1" if host == "0" * 24 + "01000000" else ("::" if set(host) == {"0"} else host)
            else:
                addr = ".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0))
            out.append(f"{addr}:{int(port, 16)}")
    return out


LINGER_S = 40.0  # how long the killed flow's children may take to stop (a watchdog's grace period included)


def flow_killed() -> Case:
    """Kill -9 a running `python -m pipelines.flow`: its Prefect server must not outlive it; it listens on loopback."""
    def body(ctx: Ctx) -> list[Result]:
        edit_params(ctx.root, lambda p: p["dynamics"].update(steps=200000))  # a stage that runs long
        env = dict(ctx.env, PREFECT_HOME=str(ctx.root / ".prefect-home"))
        log = (ctx.root / "flow.log").open("w")
        flow = spawn([PY, "-m", "pipelines.flow", "--stages", "train_dynamics", "--max-workers", "1", "--retries",
                      "0"], ctx.root, env, stdout=log, stderr=subprocess.STDOUT)
        server: dict[int, str] = {}
        deadline, seen_stage = time.monotonic() + 240, None
        while time.monotonic() < deadline and flow.poll() is None:
            tree = descendants(flow.pid)
            server = {p: c for p, c in tree.items() if "prefect.server" in c or "uvicorn" in c}
            seen_stage = next((p for p, c in tree.items() if "stages.train_dynamics" in c), None)
            if server and seen_stage:
                break
            time.sleep(0.5)
        tree = descendants(flow.pid)
        addresses = sorted({a for p in server for a in listen_addresses(p)})
        names = ("flow/killed flow leaves no Prefect server", "flow/killed flow leaves no stage running",
                 "flow/Prefect server binds to 127.0.0.1")
        expected = (f"server gone <= {LINGER_S:.0f} s after", f"dvc + stage gone <= {LINGER_S:.0f} s after",
                    "listens on 127.0.0.1 only")
        if not server or flow.poll() is not None:
            _killpg(flow.pid)
            flow.wait()
            reap(flow)
            for p in tree:
                _killpg(p)
            log.close()
            tail = "\n".join((ctx.root / "flow.log").read_text(errors="replace").splitlines()[-8:])
            got = f"no server seen (flow rc {flow.returncode})"
            return [ctx.result("harness", got, tail, n, e) for n, e in zip(names, expected)]
        os.kill(flow.pid, signal.SIGKILL)  # the flow process alone, as `kill -9 <pid>` would
        killed_at = time.monotonic()
        flow.wait()
        reap(flow)
        log.close()
        stages = {p: c for p, c in tree.items() if p not in server and "lifeline" not in c}  # dvc and the stage
        gone: dict[str, float | None] = {"server": None, "stage": None}
        while time.monotonic() < killed_at + LINGER_S and None in gone.values():
            for what, procs in (("server", server), ("stage", stages)):
                if gone[what] is None and not any(alive(p) for p in procs):
                    gone[what] = time.monotonic() - killed_at
            time.sleep(0.25)
        survivors = {p: c for p, c in tree.items() if alive(p)}
        for p in survivors:  # clean up what is left (processes this script started)
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
        tail = "\n".join((ctx.root / "flow.log").read_text(errors="replace").splitlines()[-6:])
        results = []
        for i, what in enumerate(("server", "stage")):
            procs = server if what == "server" else stages
            left = [f"{p} {short(c, 50)}" for p, c in procs.items() if p in survivors]
            results.append(ctx.result("lost", f"still running {LINGER_S:.0f} s after kill -9: {'; '.join(left)}",
                                      tail, names[i], expected[i]) if gone[what] is None
                           else ctx.result("clean", f"{len(procs)} process(es) gone {gone[what]:.1f} s after kill -9",
                                           "", names[i], expected[i]))
        loopback = bool(addresses) and all(a.startswith(("127.", "::1:")) for a in addresses)
        results.append(ctx.result("clean" if loopback else "lost" if addresses else "harness",
                                  f"listening on {', '.join(addresses) or 'nothing seen'}", "", names[2], expected[2]))
        return results

    return Case("flow/kill -9 of a running flow", "", body)


def killed_stage_run() -> Case:
    def body(ctx: Ctx) -> Result:
        name = f"pretrain_policy@{SKILL}-0"
        db = ctx.root / "mlflow.db"
        before = {run_id for run_id, _ in runs_named(db, name)}
        log = ctx.root / "killed.log"
        with log.open("w") as fh:
            proc = spawn(stage("pretrain_policy", "--skill", SKILL, "--seed", "0", "--set", "policy.epochs=100000"),
                         ctx.root, ctx.env, stdout=fh, stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and proc.poll() is None and f"pretrain {SKILL}:" not in log.read_text():
                time.sleep(0.2)
            _killpg(proc.pid)
            proc.wait()
            reap(proc)
        started = [(r, s) for r, s in runs_named(db, name) if r not in before]
        if len(started) != 1 or started[0][1] != "RUNNING":
            return ctx.result("harness", f"killed run: {started}", "\n".join(log.read_text().splitlines()[-6:]))
        killed_id = started[0][0]
        rerun = ctx.run(stage("pretrain_policy", "--skill", SKILL, "--seed", "0"))

        def checks() -> str | None:
            status = dict(runs_named(db, name)).get(killed_id)
            return None if status == "KILLED" else f"the killed run is {status}"

        result = judge_success(ctx, rerun, checks)
        if result.verdict == "clean":
            result.got = "the killed stage's run is KILLED after the re-run"
        return result

    return Case("mlflow/kill -9 a stage, re-run it", "old run marked KILLED", body)


TRAINING = re.compile(r"^dynamics: \d+/", re.M)  # train_dynamics' first progress line


def dvc_kill_during_write() -> Case:
    """kill -9 `dvc repro` of train_dynamics mid-run (and leave a half-written <out>.tmp-<pid> as a kill inside a
    save does): DVC must not take the stage as up to date, the next `dvc repro` must give a whole file, and the
    partial temporary must not stay behind."""
    names = ("dvc/kill -9 mid-stage: not up to date, re-run rebuilds",
             "dvc/re-run after the kill: its .tmp-<pid> swept or outside every DVC hash")
    expected = ("not accepted; re-run gives a whole out", "no .tmp-<pid> left, or every one ignored by DVC")

    def body(ctx: Ctx) -> list[Result]:
        def both(verdict: str, got: str, tail: str = "") -> list[Result]:
            return [ctx.result(verdict, got, tail, n, e) for n, e in zip(names, expected)]

        original = ctx.p("params.yaml").read_text()
        edit_params(ctx.root, lambda p: p["dynamics"].update(steps=200000))
        log = ctx.root / "killed.log"
        with log.open("w") as fh:
            proc = spawn(dvc("repro", "--single-item", "train_dynamics"), ctx.root, ctx.env, stdout=fh,
                         stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and proc.poll() is None and not TRAINING.search(log.read_text()):
                time.sleep(0.2)
            _killpg(proc.pid)
            proc.wait()
            reap(proc)
        if not TRAINING.search(log.read_text()):
            return both("harness", "the stage never started training", "\n".join(log.read_text().splitlines()[-6:]))
        whole = (REPO / "README.md").read_bytes()  # any bytes: a partial file as a killed save leaves it
        stale = ctx.p(f"{DYNAMICS}.tmp-{dead_pid()}")
        stale.write_bytes(whole[: len(whole) // 2])
        ctx.p("params.yaml").write_text(original)
        status = ctx.run(dvc("status", "--json", "train_dynamics"))
        try:
            pending = json.loads(status.stdout or "{}")
        except json.JSONDecodeError:
            return both("harness", f"dvc status: {status.stdout or status.last}", status.tail())
        if not pending:
            return both("lost", "dvc status: train_dynamics up to date after the kill", status.tail())
        repro = ctx.run(dvc("repro", "--single-item", "train_dynamics"))
        how = "restored from DVC's run cache" if "is cached" in repro.stdout + repro.stderr else "re-ran the stage"

        def checks() -> str | None:
            again = ctx.run(dvc("status", "--json", "train_dynamics"))
            if json.loads(again.stdout or "{}"):
                return f"dvc status after the re-run: {again.stdout}"
            return loads_as_checkpoint(ctx.root, DYNAMICS)

        first = judge_success(ctx, repro, checks)
        first.name, first.expected = names[0], expected[0]
        if first.verdict == "clean":
            first.got = f"pending after the kill ({', '.join(pending)}); the re-run {how}: whole dynamics.pt"
        left = sorted(str(p.relative_to(ctx.root)) for p in ctx.p("data").rglob("*.tmp-*"))
        from dvc.repo import Repo

        with Repo(str(ctx.root)) as repo:
            hashed = [p for p in left if not repo.dvcignore.is_ignored_file(str(ctx.root / p))]
        if hashed:
            second = ctx.result("lost", f"the re-run {how}; left {', '.join(hashed)}, seen by DVC",
                                "\n".join(repro.stdout.strip().splitlines()[-4:]), names[1], expected[1])
        elif left:
            second = ctx.result("clean", f"the re-run {how}; left {', '.join(left)}, ignored by DVC (.dvcignore); "
                                "the next flow run or run of the stage deletes it", "", names[1], expected[1])
        else:
            second = ctx.result("clean", f"the re-run {how} and swept {stale.name}", "", names[1], expected[1])
        return [first, second]

    return Case("dvc/kill -9 of dvc repro mid-stage", "", body)


def misc_cases() -> list[Case]:
    def notadb(c: Ctx) -> dict[str, str]:
        path = c.root / "notes.txt"
        path.write_text("this is not a database\n" * 50)
        return dict(c.env)

    def compare_with(uri: Callable[[Path], str]) -> Callable[[Ctx], Result]:
        def body(ctx: Ctx) -> Result:
            env = dict(notadb(ctx), MLFLOW_TRACKING_URI=uri(ctx.root / "notes.txt"))
            before = snapshot(ctx.root)
            proc = ctx.run(diwa("compare"), env=env)
            return judge_refusal(ctx, proc, before, lambda: None if (ctx.root / "notes.txt").read_text()
                                 .startswith("this is not") else "notes.txt was changed")
        return body

    def zero_inspect(ctx: Ctx) -> Result:
        h5_edit(ctx.p(DEMOS), h5_no_episodes)
        proc = ctx.run(diwa("inspect", DEMOS))
        said = next((line.strip() for line in proc.stdout.splitlines() if "episodes 0" in line), "")
        return judge_success(ctx, proc, lambda: None if said else f"stdout: {short(proc.stdout, 60)}", f"rc 0: {said}")

    def stale_tmp(ctx: Ctx) -> Result:
        stale = ctx.p(f"{DYNAMICS}.tmp-{dead_pid()}")
        stale.write_bytes(b"PK\x03\x04 half a checkpoint")
        proc = ctx.run(stage("train_dynamics"))

        def checks() -> str | None:
            if stale.exists():
                return f"lost: {stale.name} left"
            return loads_as_checkpoint(ctx.root, DYNAMICS)

        return judge_success(ctx, proc, checks, f"rc 0: {stale.name} swept, dynamics.pt whole")

    atomic_code = r"""
import sys
from pathlib import Path
import numpy as np
from diwa.atomic_files import replaced_atomically
from diwa.data.hdf5 import Episode, EpisodeWriter
folder = Path(sys.argv[1]); folder.mkdir(parents=True, exist_ok=True)
target = folder / "out.json"; target.write_text("old")
try:
    with replaced_atomically(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer fails")
except RuntimeError:
    pass
h5 = folder / "out.hdf5"; h5.write_bytes(b"old")
try:
    with EpisodeWriter(h5, kind="demos", env_name="playtable", skill="open_drawer") as writer:
        writer.add(Episode(obs={"scene": np.zeros((4, 3), np.float32)}, actions=np.zeros((4, 7), np.float32),
                           states=np.zeros((4, 2)), success=np.zeros(4, bool)))
        raise RuntimeError("the writer fails")
except RuntimeError:
    pass
left = sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)
assert not left, f"temporary files left: {left}"
assert target.read_text() == "old", "the existing file was replaced"
assert h5.read_bytes() == b"old", "the existing HDF5 file was replaced"
print("ok")
"""

    def atomic_raise(ctx: Ctx) -> Result:
        proc = ctx.run([PY, "-c", atomic_code, str(ctx.root / "atomic")])
        if proc.rc != 0 and "AssertionError" in proc.stderr:
            return ctx.result("lost", short(proc.last, 100), proc.tail())
        return judge_success(ctx, proc, lambda: None if proc.stdout.strip() == "ok" else "no ok",
                             "no .tmp-<pid> left, the old JSON and HDF5 files kept")

    return [
        Case("inspect/file with 0 episodes", "rc 0: says 0 episodes", zero_inspect),
        refusal("inspect/0 episodes -> encode_demos", "error line", stage("encode_demos", "--skill", SKILL),
                setup=lambda c: h5_edit(c.p(DEMOS), h5_no_episodes)),
        Case("compare/sqlite:/// URI of a text file", "error line", compare_with(lambda p: f"sqlite:///{p}")),
        Case("compare/URI that is a plain file", "error line", compare_with(str)),
        Case("atomic/stale .tmp-<pid> beside an output", "re-run succeeds, .tmp swept", stale_tmp),
        Case("atomic/writer raises", "no .tmp left, old file kept", atomic_raise),
    ]


def all_cases() -> list[Case]:
    return [*nan_training(), fresh_store_race(), *hdf5_cases(), *skill_cases(), *checkpoint_cases(),
            *report_cases(), *params_cases(), *missing_upstream_cases(), flow_killed(), killed_stage_run(),
            dvc_kill_during_write(), *misc_cases()]


# ----------------------------------------------------------------------------------------------- driver

def slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_")[:80]


def run_case(case: Case, base: Path, cases_dir: Path) -> list[Result]:
    root = cases_dir / slug(case.name)
    start = time.monotonic()
    try:
        if case.copy:
            copy_base(base, root)
        else:
            root.mkdir(parents=True, exist_ok=True)
        ctx = Ctx(case.name, case.expected, root, base_env(root), start)
        out = case.body(ctx)
        return out if isinstance(out, list) else [out]
    except Exception as err:  # the case could not run: report it, go on with the others
        import traceback

        return [Result(case.name, case.expected, short(f"{type(err).__name__}: {err}", 100), "harness",
                       traceback.format_exc(limit=4), time.monotonic() - start)]


def print_table(results: list[Result]) -> None:
    widths = [max(4, min(58, max(len(r.name) for r in results))), 34, 74, 13]
    head = ("case", "expected", "got", "verdict")
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    print("  ".join("-" * w for w in widths))
    for r in results:
        cells = (r.name, r.expected, r.got, r.verdict)
        print("  ".join(short(c, w).ljust(w) for c, w in zip(cells, widths)))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keep", metavar="DIR", help="work in DIR and keep it (a finished DIR/base is reused)")
    parser.add_argument("--only", metavar="PATTERN", help="run the cases whose name matches this regular expression")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    args = parser.parse_args(argv)
    cases = all_cases()
    if args.only:
        cases = [c for c in cases if re.search(args.only, c.name)]
    if args.list or not cases:
        for case in cases:
            print(f"{case.name:60s} {case.expected}")
        return 0 if cases else 2
    started = time.monotonic()
    work = Path(args.keep).resolve() if args.keep else Path(tempfile.mkdtemp(prefix="diwa-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        base = build_base(work)
        built = time.monotonic()
        cases_dir = work / "cases"
        print(f"running {len(cases)} cases, {args.jobs} at a time ...", flush=True)
        results: list[Result] = []
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            for case_results in pool.map(lambda c: run_case(c, base, cases_dir), cases):
                for r in case_results:
                    print(f"  {r.verdict:13s} {r.name} ({r.seconds:.0f} s): {short(r.got, 110)}", flush=True)
                results.extend(case_results)
    except KeyboardInterrupt:
        with _LIVE_LOCK:
            for pid in list(_LIVE):
                _killpg(pid)
        raise
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print()
    print_table(results)
    counts: dict[str, int] = {}
    for r in results:
        counts[r.verdict] = counts.get(r.verdict, 0) + 1
    print()
    print(f"{len(results)} cases: " + ", ".join(f"{n} {v}" for v, n in sorted(counts.items(), key=lambda x: -x[1])))
    bad = [r for r in results if r.verdict != "clean"]
    for r in bad:
        print(f"\n--- {r.name}: {r.verdict} ({r.got})")
        print("\n".join(f"    {line}" for line in (r.tail or "(no output)").splitlines()))
    total = time.monotonic() - started
    print(f"\ntime: {total:.0f} s in all ({built - started:.0f} s for the base DAG, {total - (built - started):.0f} s "
          f"for the cases)" + (f"; work kept in {work}" if args.keep else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
